"""The Blender side of the add-on: properties, operators, a panel and a timer.

Imported by ``__init__.register()`` only (it needs bpy); the parsing and the
sockets live in :mod:`.wire` and :mod:`.transport`, which do not.

No ``from __future__ import annotations`` here: Blender reads the property
annotations of PropertyGroup classes as objects, not strings.
"""

import time

import bpy

from .transport import TransportError, VmcReceiver, WebSocketReceiver
from .wire import match_shape_keys

POLL_INTERVAL = 1.0 / 60.0  # seconds between timer calls
RECONNECT_INTERVAL = 2.0  # seconds between WebSocket reconnection attempts
RECONNECT_TIMEOUT = 0.5  # a reconnection attempt may freeze the UI this long at most

_state = {"receiver": None, "mapping": {}, "mapping_key": None, "last_try": 0.0, "frames": 0}


def _has_shape_keys(_self, obj) -> bool:
    return obj.type == "MESH" and obj.data.shape_keys is not None


class DamLiveSettings(bpy.types.PropertyGroup):
    source: bpy.props.EnumProperty(
        name="Source",
        items=[
            ("WS", "WebSocket", "JSON frames from dam-live serve --ws"),
            ("VMC", "VMC (UDP)", "VMC blend shapes from dam-live serve --vmc HOST:PORT"),
        ],
        default="WS",
    )
    url: bpy.props.StringProperty(name="URL", default="ws://127.0.0.1:8765/")
    token: bpy.props.StringProperty(name="Token", default="", subtype="PASSWORD")
    stream: bpy.props.StringProperty(name="Stream", default="", description="Only this stream (empty: any)")
    vmc_host: bpy.props.StringProperty(name="Listen on", default="127.0.0.1")
    vmc_port: bpy.props.IntProperty(name="Port", default=39539, min=1, max=65535)
    target: bpy.props.PointerProperty(name="Mesh", type=bpy.types.Object, poll=_has_shape_keys)
    strength: bpy.props.FloatProperty(name="Strength", default=1.0, min=0.0, max=2.0)
    record: bpy.props.BoolProperty(
        name="Record keyframes", default=False,
        description="Insert a keyframe on each driven shape key at the current frame",
    )  # fmt: skip
    status: bpy.props.StringProperty(name="Status", default="stopped")


def _settings(context=None) -> DamLiveSettings:
    return (context or bpy.context).scene.dam_live


def _apply(settings: DamLiveSettings, weights: dict) -> None:
    obj = settings.target
    if obj is None or obj.data.shape_keys is None:
        return
    blocks = obj.data.shape_keys.key_blocks
    key = (obj.name, len(blocks), frozenset(weights))
    if _state["mapping_key"] != key:
        _state["mapping"] = match_shape_keys(blocks.keys(), weights)
        _state["mapping_key"] = key
    frame = bpy.context.scene.frame_current
    for name, shape_key in _state["mapping"].items():
        block = blocks.get(shape_key)
        if block is None:
            continue
        value = weights[name] * settings.strength
        block.value = min(max(value, block.slider_min), block.slider_max)
        if settings.record:
            block.keyframe_insert("value", frame=frame)


def _tick():
    receiver = _state["receiver"]
    if receiver is None:
        return None  # stopped: unregister the timer
    settings = _settings()
    if not receiver.connected:
        now = time.monotonic()
        if now - _state["last_try"] >= RECONNECT_INTERVAL:
            _state["last_try"] = now
            try:
                receiver.connect_timeout = RECONNECT_TIMEOUT
                receiver.open()
                settings.status = "connected"
            except TransportError as error:
                settings.status = f"reconnecting: {error}"
        return POLL_INTERVAL
    weights = receiver.poll()
    if weights is not None:
        _state["frames"] += 1
        _apply(settings, weights)
        if settings.status != "connected":
            settings.status = "connected"
    elif not receiver.connected:
        settings.status = f"reconnecting: {getattr(receiver, 'close_reason', '') or 'connection lost'}"
    return POLL_INTERVAL


class DAMLIVE_OT_start(bpy.types.Operator):
    """Start receiving dam_live frames and driving the mesh's shape keys"""

    bl_idname = "dam_live.start"
    bl_label = "Start"

    def execute(self, context):
        _stop()
        settings = _settings(context)
        try:
            if settings.source == "VMC":
                receiver = VmcReceiver(host=settings.vmc_host, port=settings.vmc_port)
            else:
                receiver = WebSocketReceiver(
                    settings.url, token=settings.token or None, stream=settings.stream or None
                )
            receiver.open()
        except TransportError as error:
            settings.status = str(error)
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        _state.update(receiver=receiver, mapping={}, mapping_key=None, frames=0, last_try=time.monotonic())
        settings.status = "listening" if settings.source == "VMC" else "connected"
        bpy.app.timers.register(_tick, first_interval=0.0)
        return {"FINISHED"}


class DAMLIVE_OT_stop(bpy.types.Operator):
    """Stop receiving"""

    bl_idname = "dam_live.stop"
    bl_label = "Stop"

    def execute(self, context):
        _stop()
        _settings(context).status = "stopped"
        return {"FINISHED"}


def _stop() -> None:
    receiver = _state["receiver"]
    _state["receiver"] = None
    if receiver is not None:
        receiver.close()
    if bpy.app.timers.is_registered(_tick):
        bpy.app.timers.unregister(_tick)


class VIEW3D_PT_dam_live(bpy.types.Panel):
    bl_label = "dam_live"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "dam_live"

    def draw(self, context):
        settings = _settings(context)
        layout = self.layout
        layout.prop(settings, "source", expand=True)
        if settings.source == "WS":
            layout.prop(settings, "url")
            layout.prop(settings, "token")
            layout.prop(settings, "stream")
        else:
            layout.prop(settings, "vmc_host")
            layout.prop(settings, "vmc_port")
        layout.prop(settings, "target")
        layout.prop(settings, "strength")
        layout.prop(settings, "record")
        row = layout.row()
        row.operator("dam_live.start")
        row.operator("dam_live.stop")
        layout.label(text=f"{settings.status} · {_state['frames']} frames")


CLASSES = (DamLiveSettings, DAMLIVE_OT_start, DAMLIVE_OT_stop, VIEW3D_PT_dam_live)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.dam_live = bpy.props.PointerProperty(type=DamLiveSettings)


def unregister() -> None:
    _stop()
    del bpy.types.Scene.dam_live
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
