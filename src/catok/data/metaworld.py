"""Meta-World expert-demonstration generator.

Rolls out Meta-World's scripted expert policies (``metaworld.policies.ENV_POLICY_MAP``) on the v3
benchmark tasks and stores the successful episodes in catok's own ``.npz`` format (version 1):

* ``actions``: float32 ``(N, 4)``, all kept episodes concatenated (task order, then episode order);
* ``observations``: float32 ``(N, 39)``, the observation on which each action was taken;
* ``episode_ends``: int64 ``(E,)``, exclusive cumulative end index of each episode (like the
  ``meta/episode_ends`` array of zarr replay buffers), strictly increasing, last entry ``== N``;
* ``task_names``: unicode ``(E,)``, the task of each episode (e.g. ``"reach-v3"``);
* ``instructions``: unicode ``(E,)``, the English instruction (:data:`TASK_DESCRIPTIONS`) of each episode;
* ``format_version``: int64 scalar array, ``1``;
* ``images`` (only with ``image_size > 0``): uint8 ``(N, s, s, 3)``, the RGB camera image on which
  each action was taken (camera :data:`DEFAULT_CAMERA` unless chosen), for vision-language policies.

Rendering is headless: unless ``MUJOCO_GL`` is already set, MuJoCo's EGL backend is used on Mesa's
surfaceless platform (``MUJOCO_GL=egl``, ``EGL_PLATFORM=surfaceless``: software rendering, no
display, no OSMesa needed; about 80 ms per frame on one CPU core whatever the size, so image
datasets are slow to collect). Frames are flipped vertically (MuJoCo's offscreen buffer is
bottom-up), so the corner cameras are upright.

Episodes never terminate on success in Meta-World (``terminated`` stays ``False``, episodes are
truncated at ``env.max_path_length == 500``), so an episode is stopped at the first step whose
``info["success"]`` is true (that step is kept); episodes that do not succeed within
``max_path_length`` steps are discarded.

Generation is fully deterministic: every task draws its Meta-World benchmark seed, the order in which
its 50 task variants are visited and its action noise from ``np.random.SeedSequence([seed, k])``
where ``k`` is the task's index in :data:`MT50_TASKS`. A benchmark seed holds only 50 variants, so
beyond 50 attempts per task each further pass of 50 draws new variants from the benchmark seed
``SeedSequence([seed, k, pass])``: without noise the same variant would give the same episode again.
The data of a task therefore depends only on ``seed`` and the task itself, not on the other
requested tasks nor on the number of workers.

``metaworld`` is an optional dependency (``pip install 'catok[metaworld]'``) imported lazily.
"""

from __future__ import annotations

import concurrent.futures
import logging
import multiprocessing
import os
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from .metaworld_tasks import MT10_TASKS, MT50_TASKS, TASK_DESCRIPTIONS, resolve_tasks  # noqa: F401 - re-exported

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
"""Version of catok's demonstration ``.npz`` format written by :func:`generate_metaworld`."""

ACTION_DIM = 4
OBS_DIM = 39

BUNDLED_MT10 = Path(__file__).resolve().parent / "bundled" / "metaworld-mt10.npz"
"""Path of the bundled MT10 dataset (20 successful episodes per task, seed 0, no noise)."""

DEFAULT_CAMERA = "corner"
"""Meta-World camera of recorded images (``corner``, ``corner2``, ``corner3``, ``topview``,
``behindGripper``, ``gripperPOV``)."""
CAMERAS = ("corner", "corner2", "corner3", "topview", "behindGripper", "gripperPOV")


def offscreen_rendering() -> None:
    """Select headless rendering (EGL on Mesa's surfaceless platform) unless ``MUJOCO_GL`` is set."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] == "egl":
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")


def check_render_args(image_size: int, camera: str) -> None:
    """ValueError unless ``image_size`` is 0 (no images) or an int >= 8 and ``camera`` is known."""
    if image_size == 0:
        return
    if not isinstance(image_size, int) or isinstance(image_size, bool) or image_size < 8:
        raise ValueError(f"image_size must be 0 (no images) or an int >= 8 (pixels), got {image_size!r}")
    if camera not in CAMERAS:
        raise ValueError(f"unknown Meta-World camera {camera!r}; expected one of {list(CAMERAS)}")


def make_env(mt1: Any, task: str, image_size: int = 0, camera: str = DEFAULT_CAMERA) -> Any:
    """A Meta-World env of ``task`` from a benchmark ``mt1``; rendering ``image_size``² RGB if > 0."""
    check_render_args(image_size, camera)
    if not image_size:
        return mt1.train_classes[task]()
    offscreen_rendering()
    return mt1.train_classes[task](
        render_mode="rgb_array", width=image_size, height=image_size, camera_name=camera
    )


def render_frame(env: Any) -> np.ndarray:
    """The env's current camera image, (s, s, 3) uint8, upright."""
    try:
        img = env.render()
    except Exception as e:  # MuJoCo raises its own error types when no GL context can be made
        raise RuntimeError(
            f"Meta-World rendering failed ({type(e).__name__}: {e}). Headless rendering needs Mesa's "
            f"EGL (Debian: libegl1 libegl-mesa0) with MUJOCO_GL=egl EGL_PLATFORM=surfaceless, or "
            f"MUJOCO_GL=osmesa with libosmesa6; MUJOCO_GL is {os.environ.get('MUJOCO_GL')!r}"
        ) from e
    if img is None:
        raise RuntimeError("the env does not render RGB images (build it with make_env(image_size=...))")
    return np.ascontiguousarray(np.asarray(img, dtype=np.uint8)[::-1])


def close_env(env: Any) -> None:
    """Close an env and its offscreen renderer (avoids EGL errors at interpreter exit)."""
    renderer = getattr(env, "mujoco_renderer", None)
    try:
        if renderer is not None:
            renderer.close()
    except Exception:  # pragma: no cover - a renderer that never made a context
        pass
    env.close()


def _import_metaworld() -> ModuleType:
    """Import ``metaworld`` lazily.

    Returns:
        The ``metaworld`` module.

    Raises:
        ImportError: If Meta-World is not installed.
    """
    try:
        import metaworld
        import metaworld.policies  # noqa: F401  (make ``metaworld.policies`` available)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "Meta-World is required to generate demonstrations: pip install 'catok[metaworld]'"
        ) from exc
    return metaworld


def _task_seed_sequence(task: str, seed: int) -> np.random.SeedSequence:
    """Per-task seed sequence, independent of the other requested tasks."""
    return np.random.SeedSequence([seed, MT50_TASKS.index(task)])


def _generate_task(
    task: str,
    episodes_per_task: int,
    seed: int,
    noise_std: float,
    max_attempts_factor: int,
    show_progress: bool = False,
    image_size: int = 0,
    camera: str = DEFAULT_CAMERA,
) -> dict[str, Any]:
    """Collect successful expert episodes for a single task.

    Module-level so that it can be pickled and run in a worker process.

    Args:
        task: Meta-World v3 task name.
        episodes_per_task: Number of successful episodes to keep.
        seed: Global seed.
        noise_std: Std of the Gaussian noise added to the executed actions.
        max_attempts_factor: At most ``max_attempts_factor * episodes_per_task`` attempts.
        show_progress: Show a tqdm bar over kept episodes.
        image_size, camera: record an ``image_size``² RGB image per step when > 0.

    Returns:
        A dict with ``observations`` / ``actions`` (lists of per-episode float32 arrays), ``images``
        (per-episode uint8 arrays, empty without ``image_size``),
        ``attempts`` and ``successes``.
    """
    metaworld = _import_metaworld()
    from metaworld.policies import ENV_POLICY_MAP

    ss = _task_seed_sequence(task, seed)
    benchmark_ss, rng_ss = ss.spawn(2)
    benchmark_seed = int(benchmark_ss.generate_state(1)[0])
    rng = np.random.default_rng(rng_ss)

    mt1 = metaworld.MT1(task, seed=benchmark_seed)
    env = make_env(mt1, task, image_size, camera)
    variants = list(mt1.train_tasks)
    order = rng.permutation(len(variants))
    policy = ENV_POLICY_MAP[task]()
    max_len = int(env.max_path_length)

    max_attempts = max_attempts_factor * episodes_per_task
    ep_obs: list[np.ndarray] = []
    ep_act: list[np.ndarray] = []
    ep_img: list[np.ndarray] = []
    attempts = 0
    bar = None
    if show_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes_per_task, desc=task, unit="ep", leave=False)
    try:
        with warnings.catch_warnings():
            # The scripted policies warn about their proportional gains on every call.
            warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
            while len(ep_act) < episodes_per_task and attempts < max_attempts:
                cycle, slot = divmod(attempts, len(variants))
                if slot == 0 and cycle > 0:
                    # A benchmark seed holds only 50 variants and the scripted policies are
                    # deterministic, so a second pass over them would record the same episodes
                    # again: each further pass draws a new set of variants.
                    cycle_seed = np.random.SeedSequence([seed, MT50_TASKS.index(task), cycle])
                    cycle_mt1 = metaworld.MT1(task, seed=int(cycle_seed.generate_state(1)[0]))
                    variants = list(cycle_mt1.train_tasks)
                env.set_task(variants[int(order[slot])])
                attempts += 1
                obs, _ = env.reset()
                observations = np.empty((max_len, OBS_DIM), dtype=np.float32)
                actions = np.empty((max_len, ACTION_DIM), dtype=np.float32)
                images = np.empty((max_len, image_size, image_size, 3), np.uint8) if image_size else None
                success = False
                length = 0
                for t in range(max_len):
                    action = np.clip(np.asarray(policy.get_action(obs), dtype=np.float64), -1.0, 1.0)
                    if noise_std > 0.0:
                        action = np.clip(action + rng.normal(0.0, noise_std, size=ACTION_DIM), -1.0, 1.0)
                    observations[t] = obs
                    actions[t] = action
                    if images is not None:
                        images[t] = render_frame(env)
                    length = t + 1
                    obs, _, terminated, truncated, info = env.step(action.astype(np.float32))
                    if float(info.get("success", 0.0)) > 0.0:
                        success = True
                        break
                    if terminated or truncated:
                        break
                if success:
                    ep_obs.append(observations[:length].copy())
                    ep_act.append(actions[:length].copy())
                    if images is not None:
                        ep_img.append(images[:length].copy())
                    if bar is not None:
                        bar.update(1)
                if bar is not None:
                    bar.set_postfix(attempts=attempts)
    finally:
        if bar is not None:
            bar.close()
        close_env(env)
    return {
        "observations": ep_obs,
        "actions": ep_act,
        "images": ep_img,
        "attempts": attempts,
        "successes": len(ep_act),
    }


def generate_metaworld(
    tasks: str | Sequence[str],
    episodes_per_task: int,
    seed: int = 0,
    noise_std: float = 0.0,
    workers: int = 1,
    max_attempts_factor: int = 3,
    progress: bool = True,
    image_size: int = 0,
    camera: str = DEFAULT_CAMERA,
) -> tuple[dict[str, np.ndarray], dict]:
    """Generate successful scripted-expert demonstrations on Meta-World v3 tasks.

    For each task the scripted policy is rolled out on the task's 50 training variants (visited in
    a seed-dependent permuted order, cycling) and only successful episodes are kept, until
    ``episodes_per_task`` successes were kept or ``max_attempts_factor * episodes_per_task``
    attempts were made (a warning is logged if fewer successes were collected).

    Args:
        tasks: Task specification, see :func:`resolve_tasks` (``"mt10"``, ``"reach,push"``, ...).
        episodes_per_task: Number of successful episodes to keep per task (>= 1).
        seed: Non-negative seed; same arguments give identical arrays, whatever ``workers``.
        noise_std: Std of Gaussian noise added to the expert action before execution (the noisy,
            clipped action is the one stored). ``0`` disables noise.
        workers: Number of worker processes; ``> 1`` runs whole tasks in parallel in a
            :class:`concurrent.futures.ProcessPoolExecutor` (spawn context).
        max_attempts_factor: Attempt budget per task, as a multiple of ``episodes_per_task``.
        progress: Show a tqdm progress bar (over episodes, or over tasks when parallel).
        image_size: also record an ``image_size`` x ``image_size`` RGB image of ``camera`` at every
            step (``images`` array); 0 (default) records none.
        camera: the Meta-World camera (:data:`CAMERAS`).

    Returns:
        ``(arrays, summary)``: ``arrays`` in catok's ``.npz`` format version 1 (see the module
        docstring) and ``summary`` with, per task, ``{"attempts", "successes", "success_rate",
        "mean_length"}`` plus ``"total_episodes"`` and ``"total_steps"``.

    Raises:
        ValueError: On invalid arguments or unknown task names.
        ImportError: If Meta-World is not installed.
    """
    task_list = resolve_tasks(tasks)
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
    if seed < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    if noise_std < 0:
        raise ValueError(f"noise_std must be non-negative, got {noise_std}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if max_attempts_factor < 1:
        raise ValueError(f"max_attempts_factor must be >= 1, got {max_attempts_factor}")
    check_render_args(image_size, camera)
    _import_metaworld()  # fail early, in the parent process, with a clear message

    n_workers = min(workers, len(task_list))
    logger.info(
        "generating %d successful episodes for each of %d Meta-World task(s) (seed=%d, noise_std=%g, "
        "workers=%d)",
        episodes_per_task,
        len(task_list),
        seed,
        noise_std,
        n_workers,
    )
    args = (episodes_per_task, seed, float(noise_std), max_attempts_factor)
    render = {"image_size": int(image_size), "camera": camera}
    results: list[dict[str, Any]] = []
    if n_workers <= 1:
        for task in task_list:
            results.append(_generate_task(task, *args, show_progress=progress, **render))
    else:
        ctx = multiprocessing.get_context("spawn")  # MuJoCo / torch are not fork-safe
        with concurrent.futures.ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
            futures = [pool.submit(_generate_task, task, *args, **render) for task in task_list]
            bar = None
            if progress:
                from tqdm.auto import tqdm

                bar = tqdm(total=len(futures), desc="metaworld tasks", unit="task")
            try:
                for fut in concurrent.futures.as_completed(futures):
                    fut.result()  # re-raise worker errors early
                    if bar is not None:
                        bar.update(1)
            finally:
                if bar is not None:
                    bar.close()
            results = [fut.result() for fut in futures]

    summary: dict[str, Any] = {}
    all_obs: list[np.ndarray] = []
    all_act: list[np.ndarray] = []
    all_img: list[np.ndarray] = []
    names: list[str] = []
    for task, res in zip(task_list, results, strict=True):
        lengths = [len(a) for a in res["actions"]]
        summary[task] = {
            "attempts": int(res["attempts"]),
            "successes": int(res["successes"]),
            "success_rate": float(res["successes"] / res["attempts"]) if res["attempts"] else 0.0,
            "mean_length": float(np.mean(lengths)) if lengths else 0.0,
        }
        if res["successes"] < episodes_per_task:
            logger.warning(
                "%s: only %d/%d successful episodes after %d attempts",
                task,
                res["successes"],
                episodes_per_task,
                res["attempts"],
            )
        all_obs.extend(res["observations"])
        all_act.extend(res["actions"])
        all_img.extend(res["images"])
        names.extend([task] * res["successes"])

    lengths = np.array([len(a) for a in all_act], dtype=np.int64)
    arrays: dict[str, np.ndarray] = {
        "actions": (np.concatenate(all_act) if all_act else np.zeros((0, ACTION_DIM))).astype(np.float32),
        "observations": (np.concatenate(all_obs) if all_obs else np.zeros((0, OBS_DIM))).astype(np.float32),
        "episode_ends": np.cumsum(lengths, dtype=np.int64),
        "task_names": np.array(names, dtype=np.str_),
        "instructions": np.array([TASK_DESCRIPTIONS[t] for t in names], dtype=np.str_),
        "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
    }
    if image_size:
        empty = np.zeros((0, image_size, image_size, 3), np.uint8)
        arrays["images"] = np.concatenate(all_img) if all_img else empty
        summary["images"] = {"size": int(image_size), "camera": camera}
    summary["total_episodes"] = int(len(lengths))
    summary["total_steps"] = int(lengths.sum())
    logger.info("kept %d episodes, %d steps", summary["total_episodes"], summary["total_steps"])
    return arrays, summary


def save_npz(path: str | os.PathLike[str], arrays: Mapping[str, np.ndarray]) -> Path:
    """Write ``arrays`` with :func:`numpy.savez_compressed`, atomically.

    The data is written to a temporary file in the destination directory and then moved into place
    with :func:`os.replace`, so readers never see a partially written file. Parent directories are
    created as needed. The file is written at exactly ``path`` (no ``.npz`` suffix is appended).

    Args:
        path: Destination file.
        arrays: Mapping from array name to array.

    Returns:
        The destination path.
    """
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **{k: np.asarray(v) for k, v in arrays.items()})
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp_name, 0o644)  # mkstemp creates 0600 files
        os.replace(tmp_name, dest)
    except BaseException:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
        raise
    logger.info("wrote %s (%d bytes)", dest, dest.stat().st_size)
    return dest
