"""Videos of one robot of a batched simulation (`mujica play --out`), and the live viewer (`--viewer`).

`VideoRecorder` renders offscreen, headless by default (EGL), with a camera that follows the robot's
base, writes a caption in the top-left corner and encodes H.264 .mp4 (yuv420p: every common player
plays it). It takes full generalized positions, e.g. `sim.qpos[i].numpy()`, so it works with every
simulator backend: only the robot's pose is copied, the physics stays in the simulator.

The OpenGL backend is the one MUJOCO_GL names (default egl), picked when the recorder is created:
the `mujoco.Renderer` of the bindings takes it when mujoco is first imported, which in a run is
long before this module is.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering unless told otherwise

import imageio.v2 as imageio  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image, ImageDraw, ImageFont  # noqa: E402


def _open_gl(model: mujoco.MjModel, width: int, height: int):
    """(OpenGL context current on this thread, MuJoCo render context on it), from the backend MUJOCO_GL
    names; the render context uploads the model's meshes, textures and height fields once."""
    backend = os.environ.get("MUJOCO_GL", "egl").strip().lower()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            from mujoco.glfw import GLContext
        gl = GLContext(width, height)
        gl.make_current()
        # glfw without a display only warns: the failure shows here
        context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
    except Exception as err:  # noqa: BLE001 - every backend fails its own way; the message says which
        raise RuntimeError(
            f"cannot create an OpenGL context with MUJOCO_GL={backend!r} ({type(err).__name__}: {err}); "
            "headless machines need MUJOCO_GL=egl (EGL libraries, e.g. libegl1) or MUJOCO_GL=osmesa"
        ) from err
    mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, context)
    return gl, context


def _font(size: int = 16):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font only
        return ImageFont.load_default()


class VideoRecorder:
    """Frames of one robot into an .mp4 file.

    width and height must be even (yuv420p). Beyond the model's offscreen framebuffer (640x480 unless
    its MJCF says otherwise) the recorder renders a copy of the model with a larger one: the caller's
    model is never changed.
    """

    def __init__(self, model: mujoco.MjModel, out: str, width: int = 640, height: int = 480, fps: int = 50,
                 distance: float = 2.5, elevation: float = -20.0, azimuth: float = 135.0):
        if width % 2 or height % 2 or width < 2 or height < 2:
            raise ValueError(f"video size {width}x{height}: width and height must be even (H.264 yuv420p)")
        buffer = model.vis.global_
        if width > buffer.offwidth or height > buffer.offheight:
            model = copy.deepcopy(model)
            model.vis.global_.offwidth = max(width, buffer.offwidth)
            model.vis.global_.offheight = max(height, buffer.offheight)
        self.model = model
        self.data = mujoco.MjData(model)
        self.out = str(out)
        self.width, self.height = width, height
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance, self.camera.elevation, self.camera.azimuth = distance, elevation, azimuth
        self.frames = 0
        self._font = _font()

        self._gl, self._context = _open_gl(model, width, height)
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)

        Path(self.out).parent.mkdir(parents=True, exist_ok=True)
        self._writer = imageio.get_writer(
            self.out, fps=fps, codec="libx264", quality=7, macro_block_size=1,
            pixelformat="yuv420p", ffmpeg_log_level="error",
        )

    def render(self, qpos: np.ndarray, lines: list[str] | tuple[str, ...] = ()) -> np.ndarray:
        """The (height, width, 3) uint8 frame of the robot at `qpos` (nq,), camera on its base."""
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)  # body and geom poses: all a picture needs
        mujoco.mj_camlight(self.model, self.data)
        self.camera.lookat[:] = self.data.qpos[0:3]
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, self.data, self._option, None, self.camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._context)
        frame = np.flipud(self._rgb)  # OpenGL's rows run bottom-up
        return self._caption(frame, lines) if lines else frame.copy()

    def capture(self, qpos: np.ndarray, lines: list[str] | tuple[str, ...] = ()) -> None:
        """Render the robot at `qpos` with the text `lines` top left, and append the frame."""
        self._writer.append_data(self.render(qpos, lines))
        self.frames += 1

    def _caption(self, frame: np.ndarray, lines) -> np.ndarray:
        """White text on a semi-transparent dark box in the top-left corner."""
        image = Image.fromarray(frame).convert("RGBA")
        layer = Image.new("RGBA", image.size, (0, 0, 0, 0))
        draw = ImageDraw.Draw(layer)
        pad, text = 6, "\n".join(lines)
        _, _, right, bottom = draw.multiline_textbbox((pad, pad), text, font=self._font, spacing=4)
        draw.rectangle((0, 0, right + pad, bottom + pad), fill=(0, 0, 0, 160))
        draw.multiline_text((pad, pad), text, font=self._font, fill=(255, 255, 255, 255), spacing=4)
        return np.asarray(Image.alpha_composite(image, layer).convert("RGB"))

    def close(self) -> None:
        """Finish the file and free the GL resources; safe to call twice."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._gl is not None:
            self._gl.make_current()
            self._context.free()
            self._gl.free()
            self._gl = None

    def __enter__(self) -> VideoRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def frame_every(policy_dt: float, fps: int) -> int:
    """Policy steps per video frame: 1 at 50 fps for the 50 Hz policy, 2 at 25 fps."""
    steps = 1.0 / (policy_dt * fps) if fps > 0 else 0.0
    n = round(steps)
    if n < 1 or abs(steps - n) > 1e-6:
        raise ValueError(f"fps {fps} must divide the policy rate of {1.0 / policy_dt:g} Hz (e.g. 50, 25, 10)")
    return n


def open_viewer(model: mujoco.MjModel):
    """(handle, data) of MuJoCo's passive viewer on `model`: write the pose into data.qpos, call
    mj_kinematics and handle.sync() every frame; handle.is_running() turns False when it is closed."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise RuntimeError("no display: --viewer needs one (DISPLAY is not set); write a video with --out instead")
    import mujoco.viewer

    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return mujoco.viewer.launch_passive(model, data), data
