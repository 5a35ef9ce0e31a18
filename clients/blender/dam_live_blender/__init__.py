"""dam_live for Blender: drive a mesh's shape keys from dam_live frames, live.

Sources: ``dam-live serve --ws`` (WebSocket JSON or binary frames) or VMC
blend shapes over UDP (``dam-live serve --vmc 127.0.0.1:39539``). Names are
matched to shape keys exactly, else as ARKit names in any spelling
(``jawOpen``, ``JawOpen``, ``mouthSmile_L``...).

The add-on is a folder: ``wire`` (pure parsing) and ``transport`` (sockets)
need only the standard library and import outside Blender; ``addon`` (the
panel, operators and timer) needs bpy and is loaded by :func:`register`.
"""

bl_info = {
    "name": "dam_live lip sync",
    "author": "dam_live developers",
    "version": (0, 1, 0),
    "blender": (3, 6, 0),
    "location": "3D Viewport > Sidebar > dam_live",
    "description": "Drive shape keys from a dam_live server (WebSocket frames or VMC over UDP)",
    "category": "Animation",
}


def register() -> None:
    from . import addon  # needs bpy: only inside Blender

    addon.register()


def unregister() -> None:
    from . import addon

    addon.unregister()
