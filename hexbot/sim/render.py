"""The simulated robot filmed: MuJoCo's offscreen rendering of a walk, with the truth beside the video.

`render_walk` takes the robot's qpos sampled at the video's frame rate during a simulated run
and films it from a fixed camera (`CameraPlacement`): MuJoCo renders the model, AprilTag on the
trunk included, into an offscreen OpenGL buffer (EGL on a headless machine). Beside the video it
writes what `hexbot track` needs and what checks it:

- FILE.camera.yaml: the intrinsics of the rendering camera (an ideal pinhole, the focal length
  from the field of view);
- FILE.truth.csv: the tag centre of every frame in the layout of hexbot.vision.synthetic's
  truth (t, x, y, yaw, visible), with its height above the floor as one more column.

Where no OpenGL context can be made (no EGL, or MUJOCO_GL names a backend that is not there),
the tag is drawn instead from the same simulated poses by hexbot.vision.synthetic's camera,
from the same place, and the `Film` says so: a simulated run never fails for want of a GPU.

Why a free camera (`MjvCamera`, lookat/distance/azimuth/elevation) rather than a camera in the
model: it films any compiled model without editing its XML, it has no roll (the image's up is
world +z, as hexbot.vision.synthetic.CameraMount has it), so one placement gives the same view
in both renderers, and the truth's projection is CameraMount's. The field of view and the
offscreen buffer's size are set on a copy of the model, so the caller's model is left as it was.

Pixels: MuJoCo's image has the principal point at the image centre, which is (W - 1) / 2,
(H - 1) / 2 in OpenCV's convention (pixel centres on integers), what CameraCalibration.ideal
writes; tests/test_sim_render.py checks it by detecting the rendered tag's corners against the
projection of the true ones.

Measured here (Mesa llvmpipe through EGL, a 2-core machine under load; `python tools/sim_render.py`):
9 frames/s at 1280x720 and 16 at 640x480 on hexbot.sim.model's robot, video writing included;
MuJoCo's shadows, off by default, cost 3-4x that (`render_walk(shadows=True)`). MuJoCo reads
MUJOCO_GL once, when it is first imported: `import hexbot.sim` (which sets EGL) before anything
imports mujoco, or it takes GLFW and finds no display.

Frames: floor frame = MuJoCo's world (x, y on the floor, z up, m). The tag's yaw is the direction
of the printed marker's top edge, as in hexbot.vision.synthetic.
"""

from __future__ import annotations

import copy
import csv
import math
import os
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hexbot.errors import HexbotError
from hexbot.sim import import_mujoco
from hexbot.sim.model import TAG_ID, TAG_SIZE
from hexbot.vision.film import CODECS, Film
from hexbot.vision.intrinsics import CameraCalibration
from hexbot.vision.synthetic import BodyPose, CameraMount, tag_corners_local

MUJOCO_RENDERER = "MuJoCo offscreen"
FALLBACK = "synthetic camera"
EXPOSURE = 0.8  # the brightest a white surface may be lit, of full scale: room for specular glints


# ---------------------------------------------------------------------------------------------
# Where the camera is


@dataclass(frozen=True)
class CameraPlacement:
    """A fixed camera: where it is and the point it looks at (world frame, m), its vertical field of
    view (rad) and image size (px).

    The default films a 10 s walk along +x from the origin, as the paper's external camera does:
    fixed, to the right of the walk and high above it, looking down ~60 deg at the middle of the
    walk. It holds the whole tag in view from 0.15 m behind the start to 2.4 m ahead (a walk of
    up to ~2.2 m plus the start's +-0.05 m) and 0.15 m either side of the line. Steep on purpose:
    the tracker finds the floor from the tag's pose, which is the surer the less the tag is
    foreshortened (see hexbot.fakes.run_video.camera_mount). 1280x720 because 2.5 m of walk must
    fit across the image with the tag still big enough to measure: it is 32-36 px across
    anywhere on the walk, where an image 640 px wide would give it 15-17 px. tools/sim_render.py
    prints the tracker's figures from here.
    """

    position: tuple[float, float, float] = (1.1, -1.05, 2.1)
    look_at: tuple[float, float, float] = (1.1, 0.0, 0.1)
    fovy: float = math.radians(40.0)
    width: int = 1280
    height: int = 720

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0:
            raise HexbotError(f"camera image {self.width}x{self.height}: both sides must be positive")
        if not 0 < self.fovy < math.radians(170):
            raise HexbotError(f"camera field of view {self.fovy} rad: give one between 0 and 170 deg, in rad")
        d = np.subtract(self.look_at, self.position)
        if np.linalg.norm(d) < 1e-6:
            raise HexbotError("the camera must look at a point other than where it stands")
        if math.hypot(d[0], d[1]) < 1e-3 * abs(d[2]):
            # MuJoCo's free camera takes its azimuth from the horizontal part of the view.
            raise HexbotError("a camera looking straight up or down has no azimuth: tilt it a little")

    def framing(self, path: np.ndarray) -> CameraPlacement:
        """This camera, moved to hold a walk's trunk path (n, 2) in view, world frame, m.

        A path within the stretch this placement holds (VIEW_ALONG along its walk line, from
        where it looks, and VIEW_ACROSS either side) keeps it as it is, so a straight walk is
        filmed as it always was. Another (a walk sideways, an arc, a script) gets the same camera
        turned about the vertical to the path's longest extent and centred on its middle, and
        drawn back and up in proportion where the path is wider than the view (the tag smaller
        in the image, the whole walk in it)."""
        path = np.asarray(path, dtype=float).reshape(-1, 2)
        look = np.array(self.look_at[:2])
        offset = np.array(self.position[:2]) - look  # where the camera stands from what it looks at
        axis = np.array([-offset[1], offset[0]]) / np.linalg.norm(offset)  # its walk line, at a right angle
        if _fits(path, look, axis):
            return self
        centred = path - path.mean(axis=0)
        if len(path) > 1 and np.ptp(centred, axis=0).max() > 1e-6:
            direction = np.linalg.svd(centred, full_matrices=False)[2][0]  # the longest extent
        else:
            direction = axis
        along, across = centred @ direction, centred @ np.array([-direction[1], direction[0]])
        middle = path.mean(axis=0) + direction * 0.5 * (along.max() + along.min()) + \
            np.array([-direction[1], direction[0]]) * 0.5 * (across.max() + across.min())
        # How much wider than the view: the camera backs off by as much.
        scale = max(1.0, np.ptp(along) / (VIEW_ALONG[1] - VIEW_ALONG[0]), np.ptp(across) / (2 * VIEW_ACROSS))
        turn = math.atan2(direction[1], direction[0]) - math.atan2(axis[1], axis[0])
        c, s = math.cos(turn), math.sin(turn)
        turned = np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]])
        height = self.position[2] - self.look_at[2]
        position = (*(middle + scale * turned), self.look_at[2] + scale * height)
        return replace(self, position=tuple(map(float, position)), look_at=(float(middle[0]), float(middle[1]),
                                                                             self.look_at[2]))

    @property
    def focal_px(self) -> float:
        """The focal length in pixels: half the image height over tan(fovy / 2), square pixels."""
        return self.height / 2 / math.tan(self.fovy / 2)

    def calibration(self, name: str = "sim_camera") -> CameraCalibration:
        return CameraCalibration.ideal(self.width, self.height, self.focal_px, name)

    def mount(self) -> CameraMount:
        """The same camera for hexbot.vision.synthetic (and for projecting the truth)."""
        return CameraMount(tuple(map(float, self.position)), tuple(map(float, self.look_at)))

    def mjv_camera(self, mujoco):
        """MuJoCo's free camera at this placement."""
        d = np.subtract(self.look_at, self.position)
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        camera.lookat[:] = self.look_at
        camera.distance = float(np.linalg.norm(d))
        camera.azimuth = math.degrees(math.atan2(d[1], d[0]))
        camera.elevation = math.degrees(math.atan2(d[2], math.hypot(d[0], d[1])))
        return camera


VIEW_ALONG = (-1.25, 1.3)
VIEW_ACROSS = 0.15
"""What the default placement holds in view, in metres from the point it looks at along its walk
line (-0.15 to 2.4 m from the origin) and either side of it (CameraPlacement's docstring)."""


def _fits(path: np.ndarray, look: np.ndarray, axis: np.ndarray) -> bool:
    relative = path - look
    along, across = relative @ axis, relative @ np.array([-axis[1], axis[0]])
    return bool(np.all((along >= VIEW_ALONG[0]) & (along <= VIEW_ALONG[1]) & (np.abs(across) <= VIEW_ACROSS)))


# ---------------------------------------------------------------------------------------------
# Where the tag is


@dataclass(frozen=True)
class SimTag:
    """The AprilTag 36h11 in the model: the geom carrying its texture, its id and black-square side (m).

    The defaults are hexbot.sim.model's. The texture is taken to lie on the geom's top face (+z),
    the marker's top edge towards the geom's +y: where MuJoCo puts a 2-D texture on a box (the
    model turns the geom so that this is the trunk's front).
    """

    geom: str = "tag"
    tag_id: int = TAG_ID
    size: float = TAG_SIZE


@dataclass(frozen=True)
class TagState:
    """The truth of one frame: video time (s), the printed face's centre (m; `height` is its z, the floor
    being at z = 0) and yaw (rad), and whether the whole tag is inside the image. `corners` are its 4
    corners in the world, in OpenCV's marker order."""

    t: float
    x: float
    y: float
    height: float
    yaw: float
    visible: bool
    corners: np.ndarray


def tag_states(model, frames: Sequence[tuple[float, np.ndarray]], tag: SimTag, placement: CameraPlacement,
               fps: float) -> list[TagState]:
    """Where the tag is in every frame, from the model's kinematics at each qpos (no physics, no GL)."""
    mujoco = import_mujoco()
    geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, tag.geom)
    if geom < 0:
        raise HexbotError(f"the model has no geom named {tag.geom!r} to carry the tag")
    surface = _top_surface(mujoco, model, geom)
    data = mujoco.MjData(model)
    mount, calibration = placement.mount(), placement.calibration()
    local = tag_corners_local(tag.size)
    states = []
    for i, (_, qpos) in enumerate(frames):
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        r = data.geom_xmat[geom].reshape(3, 3)
        centre = data.geom_xpos[geom] + surface * r[:, 2]
        corners = local @ r.T + centre
        top = r[:, 1]  # the marker's top edge points along the geom's +y
        states.append(TagState(i / fps, float(centre[0]), float(centre[1]), float(centre[2]),
                               math.atan2(top[1], top[0]), _inside(mount, calibration, corners), corners))
    return states


def _top_surface(mujoco, model, geom: int) -> float:
    # The printed face is the box's top: half its thickness above its centre.
    if model.geom_type[geom] != mujoco.mjtGeom.mjGEOM_BOX:
        raise HexbotError("the tag geom must be a box (a card, the texture on its top face)")
    return float(model.geom_size[geom][2])


def _inside(mount: CameraMount, calibration: CameraCalibration, corners: np.ndarray) -> bool:
    # As hexbot.vision.synthetic judges it: every corner in front of the camera and 2 px inside the image.
    cam = mount.floor_to_camera(corners)
    if np.any(cam[:, 2] <= 0):
        return False
    px = (cam @ calibration.camera_matrix.T)[:, :2] / cam[:, 2:3]
    return bool(np.all(px >= 2) and np.all(px[:, 0] <= calibration.width - 3) and
                np.all(px[:, 1] <= calibration.height - 3))


class StatePoses:
    """A PoseSource for hexbot.vision.synthetic over the frames' tag states, linear between frames."""

    def __init__(self, states: Sequence[TagState]):
        self._t = np.array([s.t for s in states])
        self._x = np.array([s.x for s in states])
        self._y = np.array([s.y for s in states])
        self._height = np.array([s.height for s in states])
        self._yaw = np.unwrap([s.yaw for s in states])

    def pose_at(self, t: float) -> BodyPose:
        def at(v):
            return float(np.interp(t, self._t, v))

        return BodyPose(at(self._x), at(self._y), at(self._yaw), at(self._height))


# ---------------------------------------------------------------------------------------------
# The film


def render_walk(model, frames: Sequence[tuple[float, np.ndarray]], path: Path | str,
                placement: CameraPlacement = CameraPlacement(), fps: float = 25.0, *, tag: SimTag = SimTag(),
                shadows: bool = False) -> Film:
    """Film the robot at each (t s, qpos) of `frames` (sampled every 1/fps s) into `path` (.mp4, .avi, .mkv).

    Writes PATH.camera.yaml and PATH.truth.csv beside it. MuJoCo renders when an OpenGL context
    can be made; otherwise the synthetic camera draws the tag (`Film.rendered_by` says which).
    `shadows` renders the robot's shadows: 3-4x the time a frame (the shadow map is 4096 px square,
    drawn by the CPU under llvmpipe), and the tag on top of the robot is never in one.
    """
    path = Path(path)
    _check_request(model, frames, path, fps)
    states = tag_states(model, frames, tag, placement, fps)
    calibration = placement.calibration()
    fourcc = CODECS[path.suffix.lower()]
    images, rendered_by = _mujoco_frames(model, frames, placement, shadows)
    if images is None:
        images = _synthetic_frames(states, placement, tag, fps, calibration)
    _write_video(path, images, fourcc, fps, (placement.width, placement.height))
    camera_file, truth_file = _beside(path, "camera.yaml"), _beside(path, "truth.csv")
    calibration.save(camera_file)
    write_truth(truth_file, states)
    caveat = None
    if rendered_by.startswith(FALLBACK):
        caveat = (f"no MuJoCo rendering here, so the synthetic camera drew the tag alone from the simulated poses, "
                  f"not the robot: {rendered_by.partition(': ')[2]}")
    return Film(path, camera_file, truth_file, tag.tag_id, tag.size, float(np.median([s.height for s in states])),
                len(states), sum(s.visible for s in states), fps, placement.width, placement.height, rendered_by, caveat)


def _check_request(model, frames, path: Path, fps: float) -> None:
    if path.suffix.lower() not in CODECS:
        raise HexbotError(f"video {path}: use a .mp4, .avi or .mkv file")
    if not path.parent.is_dir():
        raise HexbotError(f"video {path}: no such directory {path.parent}")
    if not fps > 0:
        raise HexbotError(f"video frame rate {fps}: must be positive")
    if len(frames) == 0:
        raise HexbotError("no frames to film: record (t, qpos) at the video's rate during the run")
    if any(len(q) != model.nq for _, q in frames):
        raise HexbotError(f"a frame's qpos does not have the model's {model.nq} values")
    steps = np.diff([t for t, _ in frames])
    if steps.size and (np.any(steps <= 0) or abs(float(np.median(steps)) * fps - 1) > 0.01):
        # The video's frames are 1/fps apart: frames taken at another rate would play too fast or slow.
        raise HexbotError(f"frames must be sampled every 1/{fps:g} s in time order (median step "
                          f"{float(np.median(steps)):.4f} s)")


def _mujoco_frames(model, frames, placement: CameraPlacement, shadows: bool = False
                   ) -> tuple[Iterator[np.ndarray] | None, str]:
    """MuJoCo's frames (BGR) and the renderer's name, or None and why there is no OpenGL context."""
    mujoco = import_mujoco()
    backend = _gl_backend(mujoco)
    film_model = copy.deepcopy(model)
    film_model.vis.global_.fovy = math.degrees(placement.fovy)
    # The offscreen buffer's size is fixed in the model (640x480 unless declared): make room for ours.
    film_model.vis.global_.offwidth = max(film_model.vis.global_.offwidth, placement.width)
    film_model.vis.global_.offheight = max(film_model.vis.global_.offheight, placement.height)
    _expose(film_model)
    data = mujoco.MjData(film_model)
    try:
        # The backends fail in many ways (ImportError, mujoco.FatalError, NullFunctionError,
        # AttributeError, RuntimeError), and GLFW warns on stderr as it goes: one reason is enough.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            renderer = mujoco.Renderer(film_model, placement.height, placement.width)
            first = _render(mujoco, renderer, film_model, data, frames[0][1], placement.mjv_camera(mujoco), shadows)
    except Exception as e:  # noqa: BLE001 - any failure to get a GL context means: no MuJoCo rendering
        if backend == "none":
            return None, f"{FALLBACK}: MuJoCo has no OpenGL backend (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')})"
        why = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        return None, f"{FALLBACK}: no OpenGL context with MuJoCo's {backend} backend{_late_hint(backend)} ({why[:160]})"
    return _rendered(mujoco, renderer, film_model, data, frames, placement, shadows, first), \
        f"{MUJOCO_RENDERER} ({backend.upper()})"


def _gl_backend(mujoco) -> str:
    """The OpenGL backend MuJoCo chose when it was imported ("egl", "glfw", "osmesa"; "none" if disabled).

    Not MUJOCO_GL as it is now: MuJoCo read it once, at its import, and it may have been set since.
    """
    context = getattr(mujoco, "GLContext", None)
    return context.__module__.rsplit(".", 1)[-1] if context is not None else "none"


def _late_hint(backend: str) -> str:
    # The usual way to end up with GLFW on a headless machine: mujoco imported before hexbot.sim set EGL.
    wanted = os.environ.get("MUJOCO_GL", "").lower()
    if wanted and wanted != backend:
        return f", not MUJOCO_GL={wanted}: mujoco was imported before it was set (import hexbot.sim first)"
    return ""


def _expose(model) -> None:
    """Dim the lights so that a white surface lit by all of them is not clipped at 255, as a camera's exposure would.

    A light's diffuse 0.8 plus MuJoCo's headlight (0.4 diffuse, 0.1 ambient) light a white surface
    at 1.3 of full scale, and clipping makes the pixels along the tag's edges too bright. How much
    that moves the corners depends on the card: on one with a one-cell white border (20 texture
    px a cell) the black square was seen ~0.3 px small at 33 px across (corner error 0.17 px RMS,
    0.06 px exposed), the tracked speed 1.1 % high on a 2.3 m walk (0.5 % exposed); on
    hexbot.sim.model's two-cell card, 0.01 px RMS either way. Measured with the corner check of
    tests/test_sim_render.py at the default placement.
    """
    head = model.vis.headlight
    on = np.asarray(model.light_active, dtype=bool)
    total = ((head.ambient + head.diffuse) * bool(head.active)
             + (model.light_ambient[on] + model.light_diffuse[on]).sum(axis=0))
    scale = EXPOSURE / float(np.max(total)) if np.max(total) > EXPOSURE else 1.0
    for colours in (head.ambient, head.diffuse, head.specular, model.light_ambient, model.light_diffuse,
                    model.light_specular):
        colours *= scale


def _render(mujoco, renderer, model, data, qpos: np.ndarray, camera, shadows: bool) -> np.ndarray:
    """One RGB frame of the model at `qpos`."""
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    renderer.update_scene(data, camera)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
    return renderer.render()


def _rendered(mujoco, renderer, model, data, frames, placement: CameraPlacement, shadows: bool, first: np.ndarray
              ) -> Iterator[np.ndarray]:
    import cv2

    camera = placement.mjv_camera(mujoco)
    try:
        yield cv2.cvtColor(first, cv2.COLOR_RGB2BGR)
        for _, qpos in frames[1:]:
            yield cv2.cvtColor(_render(mujoco, renderer, model, data, qpos, camera, shadows), cv2.COLOR_RGB2BGR)
    finally:
        renderer.close()


def _synthetic_frames(states: Sequence[TagState], placement: CameraPlacement, tag: SimTag, fps: float,
                      calibration: CameraCalibration) -> Iterator[np.ndarray]:
    import cv2

    from hexbot.vision.synthetic import Imaging, SyntheticCamera, TagOnRobot

    camera = SyntheticCamera(calibration, StatePoses(states), fps=fps, duration=len(states) / fps,
                             mount=placement.mount(), tag=TagOnRobot(tag.tag_id, tag.size), imaging=Imaging())
    for frame in camera:
        yield cv2.cvtColor(frame.image, cv2.COLOR_GRAY2BGR)


def _write_video(path: Path, images: Iterable[np.ndarray], fourcc: str, fps: float, size: tuple[int, int]) -> None:
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size, True)
    if not writer.isOpened():
        raise HexbotError(f"video {path}: OpenCV cannot write it with codec {fourcc}")
    try:
        for image in images:
            writer.write(image)
    finally:
        writer.release()


def write_truth(path: Path, states: Sequence[TagState]) -> None:
    """The truth CSV: hexbot.vision.synthetic's columns (t, x, y, yaw, visible), then the tag's height."""
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["t", "x", "y", "yaw", "visible", "height"])
        writer.writerows([repr(s.t), repr(s.x), repr(s.y), repr(s.yaw), int(s.visible), repr(s.height)] for s in states)


def _beside(path: Path, suffix: str) -> Path:
    return path.with_name(f"{path.name}.{suffix}")
