#version 330 core
// The preview head: morph targets blended per vertex, then lit per fragment.
//
// Morph deltas live in u_morphs (RGBA32F, 4096 texels a row): the texel of
// (morph k, kind, vertex v) is (2 * k + kind) * u_vertex_count + v, kind 0 =
// position delta, 1 = normal delta. Only the active morphs are looped over:
// u_active[i] is a morph index, u_weights[i] its weight.

#define MAX_ACTIVE 64

#define MAT_FACE 0
#define MAT_TEETH 1
#define MAT_TONGUE 2
#define MAT_EYE 3
#define MAT_LID 4
#define MAT_BROW 5
#define MAT_HAIR 6
#define MAT_SKIN 7
#define MAT_SHIRT 8

#if defined VERTEX_SHADER

in vec3 in_position;
in vec3 in_normal;
in float in_material;
in vec2 in_param;

uniform sampler2D u_morphs;
uniform int u_vertex_count;
uniform int u_morph_vertex_count;
uniform int u_active_count;
uniform int u_active[MAX_ACTIVE];
uniform float u_weights[MAX_ACTIVE];
uniform mat4 u_model;
uniform mat4 u_view_projection;

out vec3 v_world;
out vec3 v_normal;
flat out int v_material;
out vec2 v_param;

vec3 morph_texel(int index) {
    int width = textureSize(u_morphs, 0).x;
    return texelFetch(u_morphs, ivec2(index % width, index / width), 0).xyz;
}

void main() {
    vec3 position = in_position;
    vec3 normal = in_normal;
    if (gl_VertexID < u_morph_vertex_count) {
        for (int i = 0; i < u_active_count; ++i) {
            int base = 2 * u_active[i] * u_vertex_count + gl_VertexID;
            position += u_weights[i] * morph_texel(base);
            normal += u_weights[i] * morph_texel(base + u_vertex_count);
        }
    }
    vec4 world = u_model * vec4(position, 1.0);
    v_world = world.xyz;
    v_normal = mat3(u_model) * normal;
    v_material = int(in_material + 0.5);
    v_param = in_param;
    gl_Position = u_view_projection * world;
}

#elif defined FRAGMENT_SHADER

in vec3 v_world;
in vec3 v_normal;
flat in int v_material;
in vec2 v_param;

uniform vec3 u_camera;
uniform vec3 u_skin;
uniform vec3 u_lip;
uniform vec3 u_cavity;
uniform vec3 u_teeth;
uniform vec3 u_tongue;
uniform vec3 u_iris;
uniform vec3 u_hair;
uniform vec3 u_shirt;

out vec4 f_color;

vec3 to_linear(vec3 c) { return pow(c, vec3(2.2)); }
vec3 to_srgb(vec3 c) { return pow(clamp(c, 0.0, 1.0), vec3(1.0 / 2.2)); }

// a border that stays about one pixel wide at any size
float edge(float value) {
    float w = max(fwidth(value), 1e-5);
    return smoothstep(-w, w, value);
}

void main() {
    vec3 n = normalize(v_normal);
    vec3 view = normalize(u_camera - v_world);
    vec3 base;
    float shine = 0.0;       // specular strength
    float gloss = 24.0;      // specular exponent
    float occlusion = 1.0;   // fake ambient occlusion for things inside the mouth
    int m = v_material;

    if (m == MAT_FACE) {
        float lip = edge(v_param.x);
        float depth = v_param.y;
        base = mix(u_skin, u_lip, lip);
        shine = mix(0.06, 0.22, lip);
        // inner lip, then the dark cavity
        float inside = smoothstep(0.035, 0.075, depth);
        base = mix(base, u_lip * 0.75, smoothstep(0.0, 0.01, depth));
        base = mix(base, u_cavity, inside);
        shine *= 1.0 - inside;
        occlusion = 1.0 - 0.85 * inside;
    } else if (m == MAT_TEETH) {
        float t = fract(v_param.x);
        float gap = 1.0 - smoothstep(0.0, 0.09, min(t, 1.0 - t));
        base = u_teeth * (1.0 - 0.22 * gap);
        shine = 0.35;
        gloss = 40.0;
        occlusion = 1.0 - 0.55 * smoothstep(0.2, 0.9, v_param.y);
    } else if (m == MAT_TONGUE) {
        base = u_tongue;
        shine = 0.25;
        occlusion = 0.85 - 0.5 * smoothstep(0.3, 0.9, v_param.y);
    } else if (m == MAT_EYE) {
        float c = v_param.x;
        float iris = edge(c - 0.80);
        float pupil = edge(c - 0.95);
        base = mix(vec3(0.96, 0.96, 0.94), u_iris, iris);
        base = mix(base, vec3(0.03, 0.03, 0.04), pupil);
        base = mix(base, u_iris * 0.5, iris * (1.0 - pupil) * edge(0.83 - c));  // dark iris rim
        shine = 0.9;
        gloss = 90.0;
    } else if (m == MAT_LID) {
        base = mix(u_skin * 0.9, vec3(0.10, 0.06, 0.05), 1.0 - edge(v_param.x - 0.06));
        shine = 0.05;
    } else if (m == MAT_BROW) {
        base = u_hair * 0.8;
    } else if (m == MAT_HAIR) {
        base = u_hair;
        shine = 0.15;
        gloss = 12.0;
    } else if (m == MAT_SHIRT) {
        base = u_shirt;
    } else {
        base = u_skin;
        shine = 0.06;
    }

    vec3 albedo = to_linear(base);
    vec3 key_dir = normalize(vec3(-0.45, 0.65, 0.75));
    vec3 fill_dir = normalize(vec3(0.7, 0.05, 0.55));
    vec3 rim_dir = normalize(vec3(0.2, 0.5, -0.9));
    // wrapped diffuse keeps the cartoon soft; hemisphere ambient keeps shadows readable
    float key = max((dot(n, key_dir) + 0.25) / 1.25, 0.0);
    float fill = max(dot(n, fill_dir), 0.0);
    float rim = pow(1.0 - max(dot(n, view), 0.0), 3.0) * max(dot(n, rim_dir) + 0.6, 0.0);
    float sky = 0.5 + 0.5 * n.y;
    vec3 ambient = mix(vec3(0.16, 0.14, 0.15), vec3(0.30, 0.32, 0.36), sky);
    vec3 light = ambient + vec3(1.05, 0.98, 0.92) * key + vec3(0.30, 0.34, 0.42) * fill
                 + vec3(0.35) * rim;
    vec3 half_vec = normalize(key_dir + view);
    float spec = shine * pow(max(dot(n, half_vec), 0.0), gloss);
    vec3 color = albedo * light * occlusion + vec3(spec) * occlusion;
    f_color = vec4(to_srgb(color), 1.0);
}

#endif
