"""vision: everything the camera does, from frames to the figures of a trial.

The data path of `hexbot track`:

    frames -> detection -> pose / floor -> tracker -> velocity -> trial summary

- sources: frame sources (live camera, video file, folder of images), each frame with its capture time
- intrinsics: the camera model (pinhole and lens distortion), its ROS camera_info YAML file, undistortion
- charuco: calibrating the intrinsics from a ChArUco board (`hexbot calibrate-camera`)
- detection: AprilTag 36h11 detection and corner refinement, in the whole frame or a window
- pose: the tag's two IPPE poses and what settles between them
- floor: the floor plane found from a flat tag, and the floor frame that positions are given in
- tracker: the tag followed frame by frame, and `track`, a whole trial
- velocity: velocities from least-squares fits over windows of capture time
- trial: per-frame rows and their CSV, gaps, the trial summary
- plot: the path and the speed drawn (matplotlib)
- synthetic: a synthetic camera rendering a tag on a moving robot (and ChArUco boards), with the
  truth; a frame source for the tests, the benchmarks and the fake run's video

Importing the package imports nothing, OpenCV included: hexbot.cli.camera names these modules
only inside its commands, so `hexbot run` and `hexbot --help` do not load OpenCV.
"""
