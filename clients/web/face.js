// A procedurally drawn face (canvas 2D) posed by ARKit blend-shape weights.
//
// Everything is drawn in a fixed design space of DESIGN_WIDTH x DESIGN_HEIGHT
// units, scaled to the canvas. The mouth is built from the weights as two
// lips around a dark mouth interior with teeth and a tongue, so its open
// area grows with JawOpen (and MouthLowerDown / MouthUpperUp / MouthFunnel)
// and the lips meet when MouthClose cancels JawOpen.

export const DESIGN_WIDTH = 400;
export const DESIGN_HEIGHT = 480;

// The box of the design space that holds the mouth at any pose (design
// units); mouthRegion() converts it to canvas pixels. Tests crop here.
export const MOUTH_BOX = Object.freeze({ x: 120, y: 284, width: 160, height: 156 });

// The colour of the mouth interior; tests count pixels close to it.
export const MOUTH_INTERIOR_RGB = Object.freeze([46, 10, 16]);

const SKIN = "#f1c3a0";
const SKIN_SHADE = "#d99c7a";
const HAIR = "#4b2f22";
const LIP = "#c25f66";
const LIP_DARK = "#8e3a44";
const TEETH = "#f6f1e7";
const TONGUE = "#c9545e";
const IRIS = "#4f7fae";
const PUPIL = "#141c2b";
const INTERIOR = `rgb(${MOUTH_INTERIOR_RGB.join(",")})`;

const clamp01 = (v) => (v > 1 ? 1 : v > 0 ? v : 0);

/** Scale and offset mapping design units to a canvas of *width* x *height* pixels. */
export function designTransform(width, height) {
  const scale = Math.min(width / DESIGN_WIDTH, height / DESIGN_HEIGHT);
  return { scale, dx: (width - DESIGN_WIDTH * scale) / 2, dy: (height - DESIGN_HEIGHT * scale) / 2 };
}

/** MOUTH_BOX in pixels of a canvas of *width* x *height*: {x, y, width, height}. */
export function mouthRegion(width, height) {
  const { scale, dx, dy } = designTransform(width, height);
  return {
    x: dx + MOUTH_BOX.x * scale,
    y: dy + MOUTH_BOX.y * scale,
    width: MOUTH_BOX.width * scale,
    height: MOUTH_BOX.height * scale,
  };
}

/** Weight *name* from *w* (a plain object), clamped to [0, 1]; 0 if missing. */
function get(w, name) {
  const v = w[name];
  return typeof v === "number" && Number.isFinite(v) ? clamp01(v) : 0;
}

/**
 * The mouth pose (design units) for a set of weights.
 *
 * @param {Object<string, number>} w ARKit weights (PascalCase names).
 * @returns {{cx:number, top:number, bottom:number, left:number[], right:number[],
 *            upperThick:number, lowerThick:number, round:number, chin:number, gap:number}}
 */
export function mouthPose(w) {
  const jaw = get(w, "JawOpen");
  const close = get(w, "MouthClose");
  const funnel = get(w, "MouthFunnel");
  const pucker = get(w, "MouthPucker");
  const smileL = get(w, "MouthSmileLeft"), smileR = get(w, "MouthSmileRight");
  const stretchL = get(w, "MouthStretchLeft"), stretchR = get(w, "MouthStretchRight");
  const frownL = get(w, "MouthFrownLeft"), frownR = get(w, "MouthFrownRight");
  const pressL = get(w, "MouthPressLeft"), pressR = get(w, "MouthPressRight");
  const lowerL = get(w, "MouthLowerDownLeft"), lowerR = get(w, "MouthLowerDownRight");
  const upperL = get(w, "MouthUpperUpLeft"), upperR = get(w, "MouthUpperUpRight");
  const rollLower = get(w, "MouthRollLower"), rollUpper = get(w, "MouthRollUpper");
  const shift = (get(w, "MouthRight") - get(w, "MouthLeft")) * 10 + (get(w, "JawRight") - get(w, "JawLeft")) * 6;
  const press = (pressL + pressR) / 2;
  const lowerDown = (lowerL + lowerR) / 2;
  const upperUp = (upperL + upperR) / 2;

  // MouthClose is "lips together while the jaw is open": it cancels JawOpen.
  const gap = clamp01(jaw - close);
  const cx = 200 + shift;
  const rest = 338; // lip seam at rest
  const narrow = 1 - 0.38 * pucker - 0.28 * funnel;
  const halfL = 50 * narrow * (1 + 0.22 * stretchL + 0.16 * smileL);
  const halfR = 50 * narrow * (1 + 0.22 * stretchR + 0.16 * smileR);
  // Corners: smiles lift them, frowns drop them, the jaw pulls them down a little.
  const cornerY = (smile, frown) => rest - 11 * smile + 8 * frown + 10 * gap;
  let opening = 62 * gap + 12 * lowerDown + 9 * upperUp + 14 * funnel * (1 - close) - 6 * press;
  opening = Math.max(0, opening);
  const top = rest - 9 * upperUp - 0.28 * opening + 3 * press;
  const bottom = top + opening;
  return {
    cx,
    top,
    bottom,
    left: [cx - halfL, cornerY(smileL, frownL)],
    right: [cx + halfR, cornerY(smileR, frownR)],
    upperThick: Math.max(2, 10 * (1 - 0.75 * rollUpper) * (1 - 0.4 * press) + 5 * pucker + 2 * funnel),
    lowerThick: Math.max(2, 13 * (1 - 0.75 * rollLower) * (1 - 0.4 * press) + 6 * pucker + 2 * funnel),
    round: clamp01(0.9 * funnel + 0.7 * pucker),
    chin: 34 * jaw,
    gap,
  };
}

/**
 * Trace a lip edge from corner to corner (a cubic through (cx, y) at its
 * middle: the controls sit 4/3 of the way from the corners' height to y).
 * Rounded mouths (funnel / pucker) put the controls nearer the corners, so
 * the edge leaves them steeply and the opening becomes an O.
 */
function edge(ctx, from, to, cx, y, round, reverse) {
  const [ax, ay] = reverse ? to : from;
  const [bx, by] = reverse ? from : to;
  const s = 0.3 - 0.22 * round;
  const cy = (ay + by) / 2;
  ctx.bezierCurveTo(
    ax + s * (bx - ax), ay + (4 / 3) * (y - cy),
    bx - s * (bx - ax), by + (4 / 3) * (y - cy),
    bx, by,
  );
}

function drawMouth(ctx, w) {
  const p = mouthPose(w);
  const { cx, top, bottom, left, right, round } = p;
  const open = bottom - top > 0.6;

  if (open) {
    // Interior, then teeth and tongue clipped to it.
    ctx.save();
    ctx.beginPath();
    ctx.moveTo(left[0], left[1]);
    edge(ctx, left, right, cx, top, round, false);
    edge(ctx, left, right, cx, bottom, round, true);
    ctx.closePath();
    ctx.fillStyle = INTERIOR;
    ctx.fill();
    ctx.clip();
    const span = right[0] - left[0];
    ctx.fillStyle = TEETH;
    ctx.fillRect(cx - span * 0.34, top - 2, span * 0.68, 8);
    ctx.fillRect(cx - span * 0.26, bottom - 4 - 2 * p.gap, span * 0.52, 5);
    const tongueOut = get(w, "TongueOut");
    ctx.fillStyle = TONGUE;
    ctx.beginPath();
    ctx.ellipse(cx, bottom + 8 - 14 * tongueOut, span * 0.28, 9 + 6 * tongueOut, 0, 0, Math.PI * 2);
    ctx.fill();
    ctx.restore();
  }

  // Upper lip: outer edge with a cupid's bow, back along the inner edge.
  const ut = p.upperThick;
  ctx.beginPath();
  ctx.moveTo(left[0], left[1]);
  ctx.quadraticCurveTo(cx - (cx - left[0]) * 0.55, top - ut * 1.35, cx - 7, top - ut * 1.15);
  ctx.quadraticCurveTo(cx, top - ut * 0.75, cx + 7, top - ut * 1.15);
  ctx.quadraticCurveTo(cx + (right[0] - cx) * 0.55, top - ut * 1.35, right[0], right[1]);
  edge(ctx, left, right, cx, top, round, true);
  ctx.closePath();
  ctx.fillStyle = LIP;
  ctx.fill();

  // Lower lip.
  const lt = p.lowerThick;
  ctx.beginPath();
  ctx.moveTo(left[0], left[1]);
  edge(ctx, left, right, cx, bottom, round, false);
  ctx.quadraticCurveTo(cx + (right[0] - cx) * 0.5, bottom + lt * 1.45, cx, bottom + lt * 1.3);
  ctx.quadraticCurveTo(cx - (cx - left[0]) * 0.5, bottom + lt * 1.45, left[0], left[1]);
  ctx.closePath();
  const gradient = ctx.createLinearGradient(0, bottom, 0, bottom + lt * 1.4);
  gradient.addColorStop(0, LIP);
  gradient.addColorStop(1, LIP_DARK);
  ctx.fillStyle = gradient;
  ctx.fill();

  // The seam where the lips meet (or the inner rims when open).
  ctx.strokeStyle = LIP_DARK;
  ctx.lineWidth = 1.6;
  ctx.beginPath();
  ctx.moveTo(left[0], left[1]);
  edge(ctx, left, right, cx, top, round, false);
  if (open) {
    ctx.moveTo(left[0], left[1]);
    edge(ctx, left, right, cx, bottom, round, false);
  }
  ctx.stroke();
}

function drawEye(ctx, x, y, blink, look) {
  const open = 1 - clamp01(blink);
  ctx.save();
  ctx.beginPath();
  ctx.ellipse(x, y, 25, 14 * open + 0.5, 0, 0, Math.PI * 2);
  ctx.fillStyle = "#fbfbf8";
  ctx.fill();
  ctx.clip();
  ctx.fillStyle = IRIS;
  ctx.beginPath();
  ctx.arc(x + look, y, 11, 0, Math.PI * 2);
  ctx.fill();
  ctx.fillStyle = PUPIL;
  ctx.beginPath();
  ctx.arc(x + look, y, 5, 0, Math.PI * 2);
  ctx.fill();
  ctx.fillStyle = "rgba(255,255,255,0.85)";
  ctx.beginPath();
  ctx.arc(x + look + 3.5, y - 3.5, 2.4, 0, Math.PI * 2);
  ctx.fill();
  ctx.restore();
  // Upper lid line.
  ctx.strokeStyle = "#5a3a2c";
  ctx.lineWidth = 2.2;
  ctx.beginPath();
  ctx.ellipse(x, y, 25, 14 * open + 0.5, 0, Math.PI * 1.05, Math.PI * 1.95);
  ctx.stroke();
}

/**
 * Draw the face.
 *
 * @param {CanvasRenderingContext2D} ctx
 * @param {Object<string, number>} weights ARKit weights (PascalCase), 0-1.
 * @param {{width:number, height:number, blink?:number}} view Canvas size in
 *   device pixels; *blink* (0-1) is an idle blink added to EyeBlink*.
 */
export function drawFace(ctx, weights, view) {
  const w = weights || {};
  const { width, height } = view;
  const { scale, dx, dy } = designTransform(width, height);
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  const bg = ctx.createLinearGradient(0, 0, 0, height);
  bg.addColorStop(0, "#cfdde6");
  bg.addColorStop(1, "#9fb4c4");
  ctx.fillStyle = bg;
  ctx.fillRect(0, 0, width, height);
  ctx.setTransform(scale, 0, 0, scale, dx, dy);

  const jaw = get(w, "JawOpen");
  const chin = 34 * jaw;
  const puff = get(w, "CheekPuff");
  const jawShift = (get(w, "JawRight") - get(w, "JawLeft")) * 6;

  // Neck and shoulders.
  ctx.fillStyle = SKIN_SHADE;
  ctx.fillRect(160, 380, 80, 110);
  ctx.fillStyle = "#5d6b84";
  ctx.beginPath();
  ctx.moveTo(40, 480);
  ctx.quadraticCurveTo(60, 430, 160, 440);
  ctx.lineTo(240, 440);
  ctx.quadraticCurveTo(340, 430, 360, 480);
  ctx.closePath();
  ctx.fill();

  // Ears.
  ctx.fillStyle = SKIN_SHADE;
  for (const x of [72, 328]) {
    ctx.beginPath();
    ctx.ellipse(x, 240, 17, 30, 0, 0, Math.PI * 2);
    ctx.fill();
  }

  // Head: cranium, cheeks, and a jaw whose chin drops with JawOpen.
  const cheek = 6 * puff;
  ctx.beginPath();
  ctx.moveTo(78, 230);
  ctx.bezierCurveTo(70, 70, 330, 70, 322, 230);
  ctx.bezierCurveTo(322 + cheek, 300, 312 + cheek, 340 + chin * 0.4, 270 + jawShift, 376 + chin * 0.8);
  ctx.quadraticCurveTo(200 + jawShift, 420 + chin, 130 + jawShift, 376 + chin * 0.8);
  ctx.bezierCurveTo(88 - cheek, 340 + chin * 0.4, 78 - cheek, 300, 78, 230);
  ctx.closePath();
  const skin = ctx.createRadialGradient(180, 210, 40, 200, 250, 210);
  skin.addColorStop(0, "#f8d3b4");
  skin.addColorStop(0.7, SKIN);
  skin.addColorStop(1, SKIN_SHADE);
  ctx.fillStyle = skin;
  ctx.fill();

  // Hair.
  ctx.fillStyle = HAIR;
  ctx.beginPath();
  ctx.moveTo(72, 225);
  ctx.bezierCurveTo(50, 40, 350, 40, 328, 225);
  ctx.bezierCurveTo(318, 160, 290, 130, 250, 128);
  ctx.bezierCurveTo(200, 150, 140, 130, 112, 150);
  ctx.bezierCurveTo(90, 170, 84, 200, 72, 225);
  ctx.closePath();
  ctx.fill();

  // Cheek blush, raised by smiles.
  const smileL = get(w, "MouthSmileLeft"), smileR = get(w, "MouthSmileRight");
  ctx.fillStyle = "rgba(226,120,120,0.22)";
  for (const [x, s] of [[130, smileL], [270, smileR]]) {
    ctx.beginPath();
    ctx.ellipse(x, 292 - 6 * s, 24 + cheek, 14, 0, 0, Math.PI * 2);
    ctx.fill();
  }

  // Brows.
  ctx.strokeStyle = HAIR;
  ctx.lineWidth = 6;
  ctx.lineCap = "round";
  const inner = 8 * get(w, "BrowInnerUp");
  for (const [x, dir, down, outer] of [
    [150, -1, get(w, "BrowDownLeft"), get(w, "BrowOuterUpLeft")],
    [250, 1, get(w, "BrowDownRight"), get(w, "BrowOuterUpRight")],
  ]) {
    ctx.beginPath();
    ctx.moveTo(x - dir * 18, 186 - inner + 6 * down);
    ctx.quadraticCurveTo(x, 178 - inner / 2 + 4 * down, x + dir * 24, 186 - 8 * outer + 2 * down);
    ctx.stroke();
  }

  // Eyes.
  const blink = view.blink || 0;
  const lookL = 5 * (get(w, "EyeLookOutLeft") - get(w, "EyeLookInLeft"));
  const lookR = 5 * (get(w, "EyeLookInRight") - get(w, "EyeLookOutRight"));
  drawEye(ctx, 150, 218, Math.max(blink, get(w, "EyeBlinkLeft")), -lookL);
  drawEye(ctx, 250, 218, Math.max(blink, get(w, "EyeBlinkRight")), lookR);

  // Nose.
  ctx.strokeStyle = SKIN_SHADE;
  ctx.lineWidth = 3;
  ctx.beginPath();
  ctx.moveTo(203, 232);
  ctx.quadraticCurveTo(214, 272, 208, 286);
  ctx.stroke();
  ctx.fillStyle = "#c98d6e";
  const sneer = 3 * (get(w, "NoseSneerLeft") + get(w, "NoseSneerRight"));
  for (const x of [189, 211]) {
    ctx.beginPath();
    ctx.ellipse(x, 292 - sneer, 5, 3, 0, 0, Math.PI * 2);
    ctx.fill();
  }

  drawMouth(ctx, w);
  ctx.setTransform(1, 0, 0, 1, 0, 0);
}
