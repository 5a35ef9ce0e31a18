"""The preview: a procedural cartoon head whose mouth follows blend-shape weights.

Modules (import them directly; nothing heavy is imported here):

* :mod:`.mesh` -- the head and its ARKit morph targets (pure NumPy).
* :mod:`.renderer` -- :class:`~.renderer.FaceRenderer` (moderngl; headless
  through EGL), :func:`~.renderer.render_side_by_side`, shader loading.
* :mod:`.overlay` -- channel bars and labels (Pillow).
* :mod:`.writers` -- PNG folder, GIF and MP4 (ffmpeg) frame writers.
* :mod:`.window` -- the interactive moderngl-window player.
* :mod:`.live` -- record the JSON frame stream of ``dam-live serve``.
* :mod:`.compare` -- recorded vs DAM vs a baseline on one held-out utterance
  (the data of ``dam-live preview --compare``).

The command line is ``dam-live preview`` (:mod:`dam_live.cli.preview`).
"""
