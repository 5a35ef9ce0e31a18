"""From a training video to control signals: face tracking, key lip shapes, cross-mapping.

- :mod:`.track` — per-frame face landmarks of a video (MediaPipe face mesh,
  the optional ``track`` extra), lips in a head-fixed frame normalised by
  the inter-ocular distance, and the audio extracted for the aligner.
- :mod:`.keyshapes` — K representative key lip shapes, each a real frame,
  chosen so that every frame is well reconstructed from them.
- :mod:`.crossmap` — every frame as a non-negative blend of the key
  shapes: K control signals per frame, and the rig mapping file.
- :mod:`.recipe` — video + transcript to a trained model, end to end.
"""
