"""Render evaluation episodes of a trained Fetch policy to MP4 or GIF.

    python -m experiments.render RUN_DIR                        # first method, seed 0, 4 episodes
    python -m experiments.render RUN_DIR --method PEHID --seed-index 2 --episodes 8 --out pehid.mp4

RUN_DIR is a Fetch run folder (``python -m experiments.fetch_*``).  Its ``config.json``
gives the experiment options; the script (fetch_reach, fetch_push, ...) comes from
``summary.json`` or, for a run that has not finished, from the env named in the
method's checkpoint.  The env and the method's trainer are rebuilt exactly as the
experiment built them (``fetch_common.make_env`` / ``method_config`` / the method
tables), the latest checkpoint of ``--method`` is restored (the checkpoint's
fingerprint must match), and ``--episodes`` fresh episodes (resets drawn from
``--seed``, not the training evaluation set) are rolled out with the deterministic
policy (the trainer's own, jitted, episodes vmapped).  Frames come from
``envs/fetch/render.py`` (``mujoco.Renderer``, offscreen): the red sphere is the
goal; a caption bar reads method, episode, step and success, green once the
achieved goal is within 5 cm of the goal.

Output: ``.mp4`` through imageio + imageio-ffmpeg, ``.gif`` through Pillow (or
imageio); default ``RUN_DIR/videos/<method>_seed<i>.mp4``, ``.gif`` where
imageio-ffmpeg is not installed.  25 frames per second is real time (an env
step is 20 x 2 ms).

MUJOCO_GL.  Offscreen rendering needs an OpenGL backend chosen by the ``MUJOCO_GL``
environment variable before MuJoCo is imported: ``egl`` on a headless GPU machine
(the NVIDIA driver's EGL), ``osmesa`` on a CPU-only machine with libOSMesa, ``glfw``
only with a display.  Unset, this script sets ``egl``: it also works on a CPU-only
machine that has Mesa's EGL (software rendering, llvmpipe) -- the dev machine has
Mesa EGL and no libOSMesa, so ``egl`` works there and ``osmesa`` does not.

Exit code 2 with a message for: not a run folder, not a Fetch run, an unknown method
(the valid ones are listed), no checkpoint for the method, a seed index out of
range, a missing video writer, an offscreen renderer that cannot start.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import argparse
import dataclasses
import importlib.util
import json
import sys
import typing
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Dict, List, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from experiments import fetch_common as fc
from experiments import fetch_reach
from hid_jax import checkpoint, runs
from hid_jax.rollout import rollout_from

FPS = 25  # 1 / (20 substeps x 2 ms)


@dataclasses.dataclass(frozen=True)
class Script:
    """What a Fetch experiment script trains: its task, option class, method table and figure keys."""

    task: str
    options: type
    methods: Mapping[str, fc.Method]
    figure_keys: Mapping[str, Sequence[str]]


TABLE1_KEYS = {"table1": fc.TABLE1}
SCRIPTS: Dict[str, Script] = {
    "fetch_reach": Script("FetchReach", fetch_reach.ReachExperiment, fc.REACH_METHODS, fetch_reach.FIGURE_KEYS),
    "fetch_push": Script("FetchPush", fc.FetchExperiment, fc.TABLE1_METHODS, TABLE1_KEYS),
    "fetch_slide": Script("FetchSlide", fc.FetchExperiment, fc.TABLE1_METHODS, TABLE1_KEYS),
    "fetch_pick_and_place": Script("FetchPickAndPlace", fc.FetchExperiment, fc.TABLE1_METHODS, TABLE1_KEYS),
}


class RenderError(Exception):
    """A problem with the run folder, the method or the output; the CLI exits with code 2."""


# --------------------------------------------------------------------------- the run folder
@dataclasses.dataclass
class Run:
    """A Fetch run folder, read back: its script, options and the methods that have a checkpoint."""

    path: Path
    experiment: str
    script: Script
    options: Any
    methods: List[str]  # in the run's --methods order, only those with a checkpoint


def _checkpoint_fingerprints(path: Path) -> List[Dict[str, Any]]:
    return [fp for _, fp in checkpoint.read_fingerprints(path / runs.CHECKPOINTS)]


def _experiment_of(path: Path) -> str:
    """The script that made the run: summary.json's "experiment", else the env of a checkpoint."""
    summary = path / "summary.json"
    if summary.is_file():
        try:
            name = json.loads(summary.read_text()).get("experiment")
        except (OSError, ValueError, AttributeError) as err:
            raise RenderError(f"cannot read {summary}: {err}") from None
        if name not in SCRIPTS:
            raise RenderError(f"{path} is not a Fetch run (experiment {name!r}; Fetch experiments are "
                              f"{', '.join(SCRIPTS)})")
        return name
    tasks = {fp.get("env", {}).get("name") for fp in _checkpoint_fingerprints(path)}
    by_task = {s.task: name for name, s in SCRIPTS.items()}
    found = [by_task[t] for t in tasks if t in by_task]
    if len(found) != 1:
        what = f"envs {sorted(map(str, tasks))}" if tasks else "no summary.json and no checkpoint"
        raise RenderError(f"{path} is not a Fetch run ({what})")
    return found[0]


def _options(script: Script, saved: Mapping[str, Any], path: Path) -> Any:
    """The experiment options from config.json, typed as the script's option class (lists -> tuples)."""
    hints = typing.get_type_hints(script.options)
    names = {f.name for f in dataclasses.fields(script.options)}
    unknown = sorted(set(saved) - names)
    if unknown:
        raise RenderError(f"{path / runs.CONFIG_FILE} has options the Fetch experiments lack ({', '.join(unknown)})")
    values = {k: tuple(v) if typing.get_origin(hints[k]) in (tuple, typing.Tuple) and isinstance(v, list) else v
              for k, v in saved.items()}
    try:
        options = script.options(**values)
        options.validate()
    except (TypeError, ValueError) as err:
        raise RenderError(f"{path / runs.CONFIG_FILE}: {err}") from None
    return options


def open_run(run_dir) -> Run:
    """Read a Fetch run folder (RenderError if it is none)."""
    path = Path(run_dir)
    config = path / runs.CONFIG_FILE
    if not config.is_file():
        raise RenderError(f"{path} is not a run folder (no {runs.CONFIG_FILE})")
    try:
        saved = json.loads(config.read_text())
    except (OSError, ValueError) as err:
        raise RenderError(f"cannot read {config}: {err}") from None
    if not isinstance(saved, dict):
        raise RenderError(f"{config} does not hold an options object")
    experiment = _experiment_of(path)
    script = SCRIPTS[experiment]
    options = _options(script, saved, path)
    try:
        script = dataclasses.replace(script, methods=fc.with_variants(options.methods, script.methods))
        selected = fc.select(options, script.methods, script.figure_keys)
    except ValueError as err:
        raise RenderError(f"{config}: {err}") from None
    with_ckpt = [m for m in selected if checkpoint.latest_step(runs.checkpoint_dir(path, m)) is not None]
    return Run(path, experiment, script, options, with_ckpt)


# --------------------------------------------------------------------------- restore
@dataclasses.dataclass
class Restored:
    """One seed's trained runner with the env and trainer that made it."""

    run: Run
    method: str
    env: Any
    trainer: Any
    runner: Any  # one seed (the seed axis indexed away)
    chunk: int  # chunks done at the checkpoint
    seed_index: int


def choose(run: Run, method: Optional[str], seed_index: int) -> str:
    """The method to render (default: the run's first with a checkpoint); RenderError if it or the seed is not there."""
    if method is None:
        if not run.methods:
            raise RenderError(f"{run.path} holds no checkpoint yet")
        method = run.methods[0]
    if method not in run.script.methods:
        raise RenderError(f"unknown method {method!r} for {run.experiment}; methods with a checkpoint in "
                          f"{run.path}: {', '.join(run.methods) or '(none)'}")
    if method not in run.methods:
        grouped = [members for members in map(checkpoint.fingerprint_methods, _checkpoint_fingerprints(run.path))
                   if len(members) > 1 and method in members]
        if grouped:
            raise RenderError(f"{method!r} trained in one vmapped program with {grouped[0]} (--vmap-methods true); "
                              "rendering a method of such a group is not supported: train it with --vmap-methods false")
        raise RenderError(f"no checkpoint for {method!r} in {runs.checkpoint_dir(run.path, method)}; methods with "
                          f"a checkpoint: {', '.join(run.methods) or '(none)'}")
    exp = run.options
    if not 0 <= seed_index < exp.seeds:
        raise RenderError(f"--seed-index {seed_index} is out of range: the run has {exp.seeds} seed(s)")
    return method


def restore(run: Run, method: Optional[str] = None, seed_index: int = 0) -> Restored:
    """Rebuild ``method``'s env and trainer as the experiment did and restore its latest checkpoint."""
    method = choose(run, method, seed_index)
    exp = run.options
    spec_method = run.script.methods[method]
    env = fc.make_env(run.script.task, exp.batching, exp.physics)
    try:
        config = fc.method_config(spec_method, exp)
    except ValueError as err:
        raise RenderError(str(err)) from None
    trainer = fc.family_module(spec_method.family).make_train(env, config)
    if trainer.policy is None:
        raise RenderError(f"the {spec_method.family!r} trainer does not expose its deterministic policy "
                          f"({fc.FAMILIES[spec_method.family].module}: Trainer.policy)")
    # The seed keys of experiments.common.run_methods; the env is checked against the saved one.
    keys = jax.random.split(jax.random.key(exp.seed), exp.seeds)
    runner, chunk = checkpoint.load_runner(runs.checkpoint_dir(run.path, method), trainer, keys, fingerprint={
        "method": method, "env": checkpoint.env_fingerprint(env)})
    one = jax.tree.map(lambda x: x[seed_index], runner)
    return Restored(run, method, env, trainer, one, chunk, seed_index)


# --------------------------------------------------------------------------- rollout and frames
@dataclasses.dataclass
class Rollout:
    """``episodes`` whole episodes of the deterministic policy, every state kept for rendering."""

    sim: Any  # (E, T+1, ...) env sim states
    success: np.ndarray  # (E, T+1) is_success of each state
    final_success: np.ndarray  # (E,) the evaluation metric (last state)


def rollout(restored: Restored, episodes: int, seed: int = 0) -> Rollout:
    """Fresh episodes from resets drawn from ``seed``: one jitted rollout, the episodes vmapped."""
    env, act = restored.env, restored.trainer.policy
    policy = lambda runner, obs, key: act(runner, obs)

    @jax.jit
    def play(runner, key):
        k_reset, k_act = jax.random.split(key)
        states = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))
        ep = rollout_from(env, policy, runner, k_act, states, env.spec.episode_length)
        return ep.sim, env.is_success(ep.achieved, ep.goal[:, None, :]), ep.success

    sim, success, final = jax.device_get(play(restored.runner, jax.random.key(seed)))
    return Rollout(sim, np.asarray(success), np.asarray(final))


def use_gl_backend() -> None:
    """Make ``mujoco.Renderer`` use the backend ``MUJOCO_GL`` names (egl / osmesa) even where MuJoCo
    was imported before it was set: MuJoCo reads the variable once, at import, and falls back to
    glfw, which needs a display."""
    want = os.environ.get("MUJOCO_GL", "").lower().strip()
    if want not in ("egl", "osmesa"):
        return
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # another MuJoCo layout: it honoured MUJOCO_GL at import or fails below
        return
    if getattr(getattr(gl_context, "GLContext", None), "__module__", "").startswith(f"mujoco.{want}"):
        return
    try:
        gl_context.GLContext = importlib.import_module(f"mujoco.{want}").GLContext
    except Exception as err:  # e.g. no libOSMesa, or PyOpenGL already bound to another platform
        raise RenderError(_gl_advice(err)) from None


def _gl_advice(err: BaseException) -> str:
    return (f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
            f"({type(err).__name__}: {err}); use MUJOCO_GL=egl on a GPU machine or one with "
            f"Mesa EGL, osmesa where libOSMesa is installed")


def gl_problem() -> Optional[str]:
    """None if an offscreen ``mujoco.Renderer`` starts here, else why not (checked before compiling)."""
    try:
        use_gl_backend()
        import mujoco

        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>")
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        with mujoco.Renderer(model, height=8, width=8) as r:
            r.update_scene(data)
            r.render()
    except RenderError as err:
        return str(err)
    except Exception as err:  # mujoco raises FatalError / AttributeError / ImportError per backend
        return _gl_advice(err)
    return None


def frames(restored: Restored, played: Rollout, height: int = 240, width: int = 320,
           caption: bool = True) -> np.ndarray:
    """(E * (T+1), H, W, 3) uint8 frames, episode after episode (RenderError if GL cannot start)."""
    from envs.fetch.render import render_states

    e, t = played.success.shape
    flat = jax.tree.map(lambda x: np.reshape(x, (e * t,) + x.shape[2:]), played.sim)
    use_gl_backend()
    try:
        out = render_states(restored.env, SimpleNamespace(sim=flat), height=height, width=width)
    except Exception as err:  # mujoco raises FatalError / AttributeError / ImportError per backend
        raise RenderError(_gl_advice(err)) from None
    if caption:
        for i in range(e * t):
            ep, step = divmod(i, t)
            ok = bool(played.success[ep, step])
            out[i] = _caption(out[i], f"{restored.method}  seed {restored.seed_index}  episode {ep + 1}/{e}  "
                                      f"t {step:2d}  {'success' if ok else ''}", ok)
    return out


def _caption(frame: np.ndarray, text: str, ok: bool) -> np.ndarray:
    """A bar across the top: green on success, dark grey otherwise, with ``text`` where Pillow is there."""
    bar = max(10, frame.shape[0] // 14)
    frame = frame.copy()
    frame[:bar] = (40, 150, 60) if ok else (50, 50, 50)
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        return frame
    image = Image.fromarray(frame)
    ImageDraw.Draw(image).text((4, max(0, bar // 2 - 6)), text, fill=(255, 255, 255))
    return np.asarray(image)


# --------------------------------------------------------------------------- writing
def _have(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def check_writer(out: Path) -> str:
    """The writer for ``out``'s format ("ffmpeg", "pillow" or "imageio"); RenderError if none is installed."""
    suffix = out.suffix.lower()
    if suffix == ".mp4":
        if _have("imageio") and _have("imageio_ffmpeg"):
            return "ffmpeg"
        raise RenderError(f"writing {out.name} needs imageio and imageio-ffmpeg (pip install imageio "
                          f"imageio-ffmpeg); or write a GIF: --out {out.with_suffix('.gif')}")
    if suffix == ".gif":
        if _have("PIL"):
            return "pillow"
        if _have("imageio"):
            return "imageio"
        raise RenderError(f"writing {out.name} needs Pillow or imageio (pip install pillow)")
    raise RenderError(f"--out {out}: the format must be .mp4 or .gif")


def write_video(out: Path, video: np.ndarray, fps: int = FPS) -> None:
    """Write (N, H, W, 3) uint8 frames to ``out`` (.mp4 or .gif)."""
    writer = check_writer(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if writer == "ffmpeg":
        import imageio.v2 as imageio

        # 16-pixel macro blocks: imageio-ffmpeg would otherwise resize with a warning.
        with imageio.get_writer(out, fps=fps, codec="libx264", quality=7, macro_block_size=1) as w:
            for f in video:
                w.append_data(f)
    elif writer == "pillow":
        from PIL import Image

        images = [Image.fromarray(f) for f in video]
        images[0].save(out, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    else:
        import imageio.v2 as imageio

        imageio.mimsave(out, list(video), duration=1 / fps, loop=0)


def default_out(run: Run, method: str, seed_index: int) -> Path:
    suffix = ".mp4" if _have("imageio") and _have("imageio_ffmpeg") else ".gif"
    return run.path / "videos" / f"{runs.safe_name(method)}_seed{seed_index}{suffix}"


# --------------------------------------------------------------------------- the CLI
def parse_args(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.render", description=__doc__.split("\n\n")[0],
                                epilog="MUJOCO_GL: egl (headless GPU, or Mesa EGL on a CPU), osmesa (libOSMesa); "
                                       "unset, egl is used.", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run_dir", metavar="RUN_DIR", help="a Fetch run folder (python -m experiments.fetch_*)")
    p.add_argument("--method", default=None, help="method to render (default: the run's first with a checkpoint)")
    p.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds")
    p.add_argument("--episodes", type=int, default=4, help="evaluation episodes to render")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the episodes' resets")
    p.add_argument("--out", default=None, help="output .mp4 or .gif (default RUN_DIR/videos/METHOD_seedI.mp4, "
                                               ".gif without imageio-ffmpeg)")
    p.add_argument("--fps", type=int, default=FPS, help="frames per second (25 = real time)")
    p.add_argument("--height", type=int, default=240, help="frame height in pixels")
    p.add_argument("--width", type=int, default=320, help="frame width in pixels")
    p.add_argument("--no-caption", action="store_true", help="frames without the caption bar")
    args = p.parse_args(argv)
    for name in ("episodes", "fps", "height", "width"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    return args


def main(argv: Optional[Sequence[str]] = None) -> "Result":
    """Render and write the video (exit code 2 with a message on a problem); returns a :class:`Result`."""
    args = parse_args(argv)
    try:
        run = open_run(args.run_dir)
        method = choose(run, args.method, args.seed_index)
        out = Path(args.out) if args.out else default_out(run, method, args.seed_index)
        check_writer(out)  # these three before minutes of compiling
        problem = gl_problem()
        if problem is not None:
            raise RenderError(problem)
        fc.enable_compile_cache(run.options.compile_cache)
        with runs.exit_codes():
            restored = restore(run, method, args.seed_index)
        print(f"render: {run.experiment} {restored.method}, seed {args.seed_index}, checkpoint at chunk "
              f"{restored.chunk}/{restored.trainer.num_chunks}; rolling out {args.episodes} episode(s)", flush=True)
        played = rollout(restored, args.episodes, args.seed)
        video = frames(restored, played, args.height, args.width, caption=not args.no_caption)
        write_video(out, video, args.fps)
    except RenderError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"{out}: {len(video)} frames of {video.shape[2]}x{video.shape[1]}, success per episode "
          f"{played.final_success.tolist()}")
    return Result(out, restored, played, video)


@dataclasses.dataclass
class Result:
    """What :func:`main` wrote and from what."""

    out: Path
    restored: Restored
    rollout: Rollout
    video: np.ndarray  # (frames, H, W, 3) uint8


if __name__ == "__main__":
    main(sys.argv[1:])
