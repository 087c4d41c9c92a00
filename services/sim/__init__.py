"""The sim room, the top floor: the simulated planar arm (the plant), the in-process harness
that drives the services' own cores through Algorithm 1, and the honest verdict of a run.

It stands on ``services.world`` (the procedural tabletop the eye-in-hand camera sees, the same
world the segmenter's training data is rendered from) and on the composer's, the servo's and
the segmenter's cores. Nothing heavy is imported here.
"""
