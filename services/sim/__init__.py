"""The sim room: the planar arm and the procedural tabletop world its eye-in-hand camera sees.

``services.world`` (numpy + OpenCV only) holds the objects, scenes, the top-down camera
renderer, masks and prompts; the same renderer makes the segmenter's synthetic training data, so
the simulated camera sees exactly the world the model was trained on. Nothing heavy is imported
here.
"""
