"""Frames of dataset segments, drawn offscreen by MuJoCo from the stored simulator state.

A clip is one segment of ``query_len`` steps. Its frames are tiled row by row into one JPEG
"film strip" (``columns`` frames a row), so the page loads one file per clip and draws frame
``t`` of both clips of a pair from one clock: they cannot drift apart.

Headless rendering needs ``MUJOCO_GL`` set before MuJoCo is imported (``egl``, or ``osmesa``);
``render_clips`` therefore draws in spawned worker processes that set it first, whatever the
calling process imported already. Debian: ``libegl1 libgl1-mesa-dri`` (EGL) or ``libosmesa6``.
"""
from __future__ import annotations

import dataclasses
import io
import os
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from prefmmt_jax.data.atomic import atomic_write_bytes
from prefmmt_jax.errors import PrefMMTInputError

GL_BACKENDS = ("egl", "osmesa", "glfw")
LOCOMOTION_FIELDS = ("qpos", "qvel")
CLIP_SUFFIX = ".jpg"


@dataclasses.dataclass(frozen=True)
class RenderSpec:
    """How every clip of a labelling folder is drawn (recorded in its ``labeling.json``)."""

    domain: str                 # "locomotion" | "metaworld"
    task: str                   # hopper / walker2d / sweep-into / ...
    xml_path: str               # the model the stored states belong to
    camera: str                 # a camera of that model
    size: int = 240             # frame width = height, pixels
    columns: int = 10           # frames a row in the film strip
    quality: int = 85           # JPEG quality
    rotate_180: bool = False    # turn frames upside down (MetaWorld's corner cameras)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def state_fields(self) -> Tuple[str, ...]:
        if self.domain == "metaworld":
            from prefmmt_jax.envs.metaworld import RENDER_STATE_FIELDS
            return RENDER_STATE_FIELDS
        return LOCOMOTION_FIELDS


def grid_shape(n_frames: int, columns: int) -> Tuple[int, int]:
    """(columns, rows) of a film strip of ``n_frames``."""
    cols = max(1, min(int(columns), int(n_frames)))
    return cols, -(-int(n_frames) // cols)


def tile_frames(frames: np.ndarray, columns: int) -> np.ndarray:
    """uint8 [T, H, W, 3] -> one image [rows*H, cols*W, 3], frame t at (t // cols, t % cols)."""
    t, h, w, c = frames.shape
    cols, rows = grid_shape(t, columns)
    padded = np.zeros((rows * cols, h, w, c), np.uint8)
    padded[:t] = frames
    return padded.reshape(rows, cols, h, w, c).transpose(0, 2, 1, 3, 4).reshape(rows * h, cols * w, c)


def untile_frames(image: np.ndarray, n_frames: int, size: int, columns: int) -> np.ndarray:
    """The inverse of ``tile_frames`` (what the page does when it draws a frame)."""
    cols, rows = grid_shape(n_frames, columns)
    grid = image.reshape(rows, size, cols, size, image.shape[-1]).transpose(0, 2, 1, 3, 4)
    return grid.reshape(rows * cols, size, size, image.shape[-1])[:n_frames]


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=int(quality))
    return buffer.getvalue()


def decode_image(path: str) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"))


class SegmentRenderer:
    """One model, one offscreen context; ``frames(states)`` draws a segment's steps."""

    def __init__(self, spec: RenderSpec):
        import mujoco

        self.spec = spec
        try:
            self.model = mujoco.MjModel.from_xml_path(spec.xml_path)
        except Exception as exc:  # MuJoCo's parser raises ValueError with its message
            raise PrefMMTInputError(f"cannot load the model ({exc})", file=spec.xml_path) from exc
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, spec.size)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, spec.size)
        self.data = mujoco.MjData(self.model)
        if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, spec.camera) < 0:
            names = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise PrefMMTInputError(f"no camera {spec.camera!r} in the model", file=spec.xml_path,
                                    field="camera", expected=f"one of {names}")
        self.renderer = mujoco.Renderer(self.model, spec.size, spec.size)

    def _set_state(self, state: Mapping[str, np.ndarray]) -> None:
        import mujoco

        if self.spec.domain == "metaworld":
            from prefmmt_jax.envs.metaworld import apply_render_state
            apply_render_state(self.model, self.data, self.spec.task, state)
            return
        self.data.qpos[:] = state["qpos"]
        self.data.qvel[:] = state["qvel"]
        mujoco.mj_forward(self.model, self.data)

    def frames(self, states: Mapping[str, np.ndarray]) -> np.ndarray:
        """uint8 [T, size, size, 3]: frame t shows ``{field: states[field][t]}``."""
        import mujoco

        n = len(states["qpos"])
        out = np.empty((n, self.spec.size, self.spec.size, 3), np.uint8)
        for t in range(n):
            self._set_state({k: v[t] for k, v in states.items()})
            self.renderer.update_scene(self.data, camera=self.spec.camera)
            # shadows and reflections cost 4x on a software (llvmpipe) context and add little here
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            frame = self.renderer.render()
            out[t] = frame[::-1, ::-1] if self.spec.rotate_180 else frame
        return out

    def close(self) -> None:
        self.renderer.close()


def check_state_width(spec: RenderSpec, states: Mapping[str, np.ndarray], file: Optional[str] = None) -> None:
    """Refuse states of another model before any worker starts (qpos / qvel widths)."""
    import mujoco

    model = mujoco.MjModel.from_xml_path(spec.xml_path)
    for field, want in (("qpos", model.nq), ("qvel", model.nv)):
        have = np.asarray(states[field]).shape[-1]
        if have != want:
            raise PrefMMTInputError(f"has {have} columns but the {spec.task} model has {want}",
                                    file=file, field=f"infos/{field}", expected=f"{want} columns")


# --------------------------------------------------------------------------- worker pool

_WORKER: Dict[str, SegmentRenderer] = {}


def _init_worker(spec: RenderSpec, gl: str) -> None:
    os.environ["MUJOCO_GL"] = gl
    if gl == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    try:
        _WORKER["renderer"] = SegmentRenderer(spec)
    except Exception as exc:  # a failing initializer makes Pool respawn workers forever: report it per job
        _WORKER["error"] = f"{type(exc).__name__}: {exc}"


def _render_job(job: Tuple[str, Dict[str, np.ndarray]]) -> str:
    path, states = job
    if "error" in _WORKER:
        raise RuntimeError(_WORKER["error"])
    renderer = _WORKER["renderer"]
    frames = renderer.frames(states)
    atomic_write_bytes(path, encode_jpeg(tile_frames(frames, renderer.spec.columns), renderer.spec.quality))
    return path


def render_clips(spec: RenderSpec, jobs: Sequence[Tuple[str, Dict[str, np.ndarray]]], workers: int = 1,
                 gl: Optional[str] = None, progress: bool = True) -> List[str]:
    """Draw every ``(path, states)`` job into its film strip (atomic writes), ``workers`` processes.

    Returns the paths written. ``gl`` (default ``$MUJOCO_GL`` or ``egl``) picks the headless backend."""
    from tqdm.auto import tqdm
    import multiprocessing

    gl = (gl or os.environ.get("MUJOCO_GL") or "egl").lower()
    if gl not in GL_BACKENDS:
        raise PrefMMTInputError(f"unknown GL backend {gl!r}", field="gl", expected=f"one of {GL_BACKENDS}")
    if not jobs:
        return []
    workers = max(1, min(int(workers), len(jobs)))
    done: List[str] = []
    bar = tqdm(total=len(jobs), desc="rendering clips", unit="clip", disable=not progress)
    # "spawn": a fresh interpreter reads MUJOCO_GL before MuJoCo loads, and forking a process that
    # runs JAX threads can deadlock.
    context = multiprocessing.get_context("spawn")
    try:
        with context.Pool(workers, initializer=_init_worker, initargs=(spec, gl)) as pool:
            for path in pool.imap_unordered(_render_job, jobs, chunksize=1):
                done.append(path)
                bar.update(1)
    except PrefMMTInputError:
        raise
    except Exception as exc:
        raise PrefMMTInputError(
            f"offscreen rendering failed ({type(exc).__name__}: {exc})", field="gl",
            expected=f"a working MUJOCO_GL={gl} (Debian: apt-get install libegl1 libgl1-mesa-dri for egl, "
                     "libosmesa6 for osmesa)") from exc
    finally:
        bar.close()
    return done
