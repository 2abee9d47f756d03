"""vision: everything the camera does, from frames to the trial's figures.

- sources: frame sources (live camera, video file, folder of images), each frame with its capture time.

Importing this package imports nothing (OpenCV included): `hexbot run` and `hexbot --help`
reach hexbot.camera_cli, which names these modules only inside its commands.
"""
