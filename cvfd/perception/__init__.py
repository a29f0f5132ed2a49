"""Perception: the pose of the slot to plant into, from one RGB-D image.

The slot prior (panel spec + nominal pose) says roughly where the slot is; the camera
looks at it from a view pose; a segmenter finds the slot's opening around the prior's
pixel; the mask's rim, de-projected with the depth, gives the slot's pose; sanity
checks refuse what the image cannot support (typed PerceptionError).
"""
