"""Checkpoint / resume, clean stops on signals, run-folder rules, metrics log and the plot CLI.

One tiny BitFlip trainer (tests/resume_job.py: DQN+HER with PCHID and the Interaction
TEST, so replay, HID buffer, K and PRNG keys are all in the runner) is compiled once
here; the subprocess tests share a persistent compilation cache so only the first one
compiles.
"""

import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from experiments import common, plot
from hid_jax import checkpoint, cli, parallel, runs, training
from hid_jax.checkpoint import CheckpointError, Checkpointing
from hid_jax.discrete import DiscreteConfig, make_train
from tests import resume_job

CHUNKS = 6
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny():
    env, trainer, keys = resume_job.make(CHUNKS)
    return env, trainer, keys


@pytest.fixture(scope="module")
def reference(tiny):
    """The uninterrupted run of CHUNKS chunks: flat {path: array} of runner and metrics."""
    _, trainer, keys = tiny
    runner, metrics = training.run(trainer, keys)
    return resume_job.flat(runner), resume_job.flat(metrics), metrics


def shorter(trainer, chunks):
    """The same trainer (same compiled chunk) with a budget of ``chunks`` chunks."""
    config = dataclasses.replace(trainer.config, num_iterations=chunks * trainer.config.eval_every)
    return trainer._replace(num_chunks=chunks, config=config)


def spec(directory, env, **kw):
    return Checkpointing(directory, fingerprint={"env": checkpoint.env_fingerprint(env)}, **kw)


def assert_same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def results_of(path: Path) -> dict:
    data = np.load(path)
    return {k: data[k] for k in data.files}


def reference_npz(reference) -> dict:
    runner, metrics, _ = reference
    return {**{"runner" + k: v for k, v in runner.items()}, **{"metrics" + k: v for k, v in metrics.items()}}


# ------------------------------------------------------------------ in-process resume

def test_stop_then_resume_is_bit_identical(tiny, reference, tmp_path):
    """N chunks, stop (saved), resume, N more == 2N uninterrupted: params, buffers, K, keys, metrics."""
    env, trainer, keys = tiny
    ref_runner, ref_metrics, _ = reference
    assert any("replay" in k for k in ref_runner) and any("hid_buffer" in k for k in ref_runner)
    assert any("schedule" in k for k in ref_runner) and any(".key" in k for k in ref_runner)

    def stop_after_3(i, metrics):
        if i == 2:
            training.request_stop(signal.SIGTERM)

    try:
        with pytest.raises(training.Interrupted) as stop:
            training.run(trainer, keys, stop_after_3, checkpoint=spec(tmp_path, env, every=5))
    finally:
        training.clear_stop()
    assert stop.value.chunk == 3 and stop.value.saved and stop.value.exit_code == 143
    assert checkpoint.latest_step(tmp_path) == 3  # saved on the stop request, though every=5
    seen = []
    runner, metrics = training.run(trainer, keys, lambda i, m: seen.append(i),
                                   checkpoint=spec(tmp_path, env, every=5, resume=True))
    assert seen == [3, 4, 5]  # only the chunks not done before
    assert training.jitted(trainer)[1]._cache_size() == 1  # the restored runner reuses the compiled chunk
    assert_same(resume_job.flat(runner), ref_runner)
    assert_same(resume_job.flat(metrics), ref_metrics)
    assert checkpoint.latest_step(tmp_path) == CHUNKS  # and the end is saved


def test_finished_run_extends_and_keeps_last_few(tiny, reference, tmp_path):
    """A finished run of N chunks resumed with a 2N budget equals 2N from the start; keep=2 keeps 2."""
    env, trainer, keys = tiny
    training.run(shorter(trainer, 3), keys, checkpoint=spec(tmp_path, env, keep=2))
    assert checkpoint.all_steps(tmp_path) == [2, 3]
    assert json.loads((tmp_path / "config.json").read_text())["num_chunks"] == 3
    runner, metrics = training.run(trainer, keys, checkpoint=spec(tmp_path, env, keep=2, resume=True))
    assert_same(resume_job.flat(runner), reference[0])
    assert_same(resume_job.flat(metrics), reference[1])
    assert checkpoint.all_steps(tmp_path) == [5, 6]
    saved = json.loads((tmp_path / "config.json").read_text())  # the config used, beside the checkpoint
    assert saved["num_chunks"] == CHUNKS and saved["trainer_config"]["hid"] == "pchid"
    assert saved["env"]["name"] == "BitFlip" and saved["env"]["config"]["n_bits"] == 4
    # resuming the finished run again just restores it
    runner2, metrics2 = training.run(trainer, keys, checkpoint=spec(tmp_path, env, resume=True))
    assert_same(resume_job.flat(metrics2), reference[1])


def test_a_method_variant_checkpoints_and_resumes(tiny, reference, tmp_path):
    """A variant's checkpoint folder has no glob characters (orbax globs the path when it saves, and
    a save under ``X[a=1]`` could not be read back): its brackets become parentheses and the run
    resumes into the uninterrupted one.  A folder with glob characters is refused by name."""
    env, trainer, keys = tiny
    directory = runs.checkpoint_dir(tmp_path, 'PEHID[joint_update="alternate"; k_max=3] + X*?')
    assert directory.name == 'PEHID(joint_update="alternate";_k_max=3)_+_X__'
    assert checkpoint.glob_problem(directory) is None
    training.run(shorter(trainer, 3), keys, checkpoint=spec(directory, env))
    runner, metrics = training.run(trainer, keys, checkpoint=spec(directory, env, resume=True))
    assert_same(resume_job.flat(runner), reference[0])
    assert_same(resume_job.flat(metrics), reference[1])
    for bad in ("PEHID[hid_weight=0.1]", "runs/*", "a?b"):
        with pytest.raises(ValueError, match=r"Checkpointing.directory: .* holds .*orbax-checkpoint globs"):
            Checkpointing(tmp_path / bad)


def test_compile_apart_resumes_into_the_same_run(tiny, reference, tmp_path):
    """Chunks compiled apart (training.compiled_apart), saved, resumed apart: the uninterrupted
    one-program run, bit for bit; a trainer without iteration parts is refused by name.  The
    metrics' shapes that the resume restores into come from the lowered parts, not a second
    trace of the whole chunk: the same tree, shapes and dtypes as that trace gives."""
    env, trainer, keys = tiny
    mesh = parallel.make_mesh()
    init, chunk = training.jitted(trainer, mesh)
    abstract = jax.eval_shape(init, keys)
    from_parts = training.apart_metrics(trainer, training.lowered_apart(trainer, mesh, abstract))
    with jax.set_mesh(mesh):
        one_program = jax.eval_shape(chunk, abstract)[1]
    shape_of = lambda tree: jax.tree.map(lambda s: (s.shape, s.dtype), tree)
    assert jax.tree.structure(from_parts) == jax.tree.structure(one_program)
    assert shape_of(from_parts) == shape_of(one_program)
    training.run(shorter(trainer, 3), keys, checkpoint=spec(tmp_path, env), compile_apart=True)
    runner, metrics = training.run(trainer, keys, checkpoint=spec(tmp_path, env, resume=True), compile_apart=True)
    assert_same(resume_job.flat(runner), reference[0])
    assert_same(resume_job.flat(metrics), reference[1])
    with pytest.raises(ValueError, match="no iteration_parts"):
        training.run(trainer._replace(iteration_parts=None), keys, compile_apart=True)


def test_same_seed_same_config_same_metrics(tiny, reference):
    _, trainer, keys = tiny
    _, metrics = training.run(trainer, keys)
    assert_same(resume_job.flat(metrics), reference[1])
    ret = np.asarray(metrics["train"]["episode_return"])
    assert not np.array_equal(ret[0], ret[1])  # the two seeds differ


@pytest.fixture(scope="module")
def saved_run(tiny, tmp_path_factory):
    """A checkpoint folder of 3 chunks (async saves off, to test the synchronous path too)."""
    env, trainer, keys = tiny
    d = tmp_path_factory.mktemp("saved")
    training.run(shorter(trainer, 3), keys, checkpoint=spec(d, env, every=3, async_save=False))
    return d


def test_incompatible_checkpoints_are_refused(tiny, saved_run, tmp_path):
    env, trainer, keys = tiny
    other_lr = make_train(env, dataclasses.replace(trainer.config, lr=2e-3),
                          eval_states=jax.vmap(env.reset)(jax.random.split(jax.random.key(5), 8)))
    with pytest.raises(CheckpointError, match=r"incompatible[\s\S]*trainer_config\.lr: saved 0\.001, now 0\.002"):
        training.run(other_lr, keys, checkpoint=spec(saved_run, env, resume=True))
    env5 = envs.make("BitFlip", n_bits=5, episode_length=6)
    other_env = make_train(env5, trainer.config, eval_states=jax.vmap(env5.reset)(jax.random.split(jax.random.key(5), 8)))
    with pytest.raises(CheckpointError, match=r"env\.config\.n_bits: saved 4, now 5"):
        training.run(other_env, keys, checkpoint=spec(saved_run, env5, resume=True))
    with pytest.raises(CheckpointError, match="seed_keys"):
        training.run(trainer, jax.random.split(jax.random.key(1), 2), checkpoint=spec(saved_run, env, resume=True))
    with pytest.raises(CheckpointError, match="chunk 3, beyond this run's 2 chunks"):
        training.run(shorter(trainer, 2), keys, checkpoint=spec(saved_run, env, resume=True))
    # a checkpoint from a version whose chunk reported other metrics (the history is saved by leaf order)
    def chunk_with_a_new_metric(runner):
        runner, metrics = trainer.chunk(runner)
        return runner, {**metrics, "train": {**metrics["train"], "a_new_metric": jnp.zeros(())}}
    with pytest.raises(CheckpointError, match=r"metric history of \d+ leaves, this run's chunk reports \d+: "
                                              r"it was written by a hid-jax whose training metrics differ") as err:
        training.run(trainer._replace(chunk=chunk_with_a_new_metric), keys, checkpoint=spec(saved_run, env, resume=True))
    saved, now = map(int, re.search(r"of (\d+) leaves, .* reports (\d+)", str(err.value)).groups())
    assert now == saved + 1
    # a fresh run never overwrites existing checkpoints
    with pytest.raises(CheckpointError, match="already holds checkpoints"):
        training.run(trainer, keys, checkpoint=spec(saved_run, env))


def test_missing_and_corrupt_checkpoints_are_refused(tiny, saved_run, tmp_path):
    env, trainer, keys = tiny
    with pytest.raises(CheckpointError, match="nothing to resume.*does not exist"):
        training.run(trainer, keys, checkpoint=spec(tmp_path / "none", env, resume=True))
    empty = tmp_path / "empty"
    shutil.copytree(saved_run, empty)
    shutil.rmtree(empty / "3")
    with pytest.raises(CheckpointError, match="no complete checkpoint"):
        training.run(trainer, keys, checkpoint=spec(empty, env, resume=True))
    corrupt = tmp_path / "corrupt"
    shutil.copytree(saved_run, corrupt)
    for f in (corrupt / "3" / "state").rglob("*"):
        if f.is_file() and f.name != "commit_success.txt":
            f.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="unreadable"):
        training.run(trainer, keys, checkpoint=spec(corrupt, env, resume=True))
    bad_config = tmp_path / "bad_config"
    shutil.copytree(saved_run, bad_config)
    (bad_config / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="config.json is unreadable"):
        training.run(trainer, keys, checkpoint=spec(bad_config, env, resume=True))
    with pytest.raises(ValueError, match="Checkpointing.every"):
        Checkpointing(tmp_path, every=0)


def test_load_runner_restores_the_run_and_writes_nothing(tiny, saved_run):
    """checkpoint.load_runner (render, benchmarks): the saved runner as the run left it, checked
    against the rebuilt trainer, and the folder untouched (even for a longer budget, which a
    resume would record)."""
    env, trainer, keys = tiny
    files = lambda: {p: p.stat().st_mtime_ns for p in saved_run.rglob("*")}
    before, config = files(), (saved_run / "config.json").read_text()
    runner, chunk = checkpoint.load_runner(saved_run, trainer, keys, fingerprint={"env": checkpoint.env_fingerprint(env)})
    assert chunk == 3 and files() == before and (saved_run / "config.json").read_text() == config
    three, _ = training.run(shorter(trainer, 3), keys)
    assert_same(resume_job.flat(runner), resume_job.flat(three))
    env5 = envs.make("BitFlip", n_bits=5, episode_length=6)
    with pytest.raises(CheckpointError, match=r"env\.config\.n_bits: saved 4, now 5"):
        checkpoint.load_runner(saved_run, trainer, keys, fingerprint={"env": checkpoint.env_fingerprint(env5)})
    other_lr = make_train(env, dataclasses.replace(trainer.config, lr=2e-3),
                          eval_states=jax.vmap(env.reset)(jax.random.split(jax.random.key(5), 8)))
    with pytest.raises(CheckpointError, match=r"trainer_config\.lr"):
        checkpoint.load_runner(saved_run, other_lr, keys)
    with pytest.raises(ValueError, match="read_only needs spec.resume"):
        checkpoint.Manager(Checkpointing(saved_run), {"num_chunks": 1}, read_only=True)


def test_tree_digest_tells_trees_apart():
    a = {"x": np.arange(3), "k": jax.random.key(0)}
    assert checkpoint.tree_digest(a) == checkpoint.tree_digest({"x": np.arange(3), "k": jax.random.key(0)})
    assert checkpoint.tree_digest(a) != checkpoint.tree_digest({"x": np.arange(3), "k": jax.random.key(1)})
    assert checkpoint.tree_digest(a) != checkpoint.tree_digest({"x": np.arange(3.0), "k": jax.random.key(0)})


def test_sigint_in_process_saves_and_reports_130(tiny, tmp_path):
    env, trainer, keys = tiny

    def interrupt(i, metrics):
        if i == 1:
            os.kill(os.getpid(), signal.SIGINT)

    before = signal.getsignal(signal.SIGINT)
    with training.stop_on_signals():
        with pytest.raises(training.Interrupted) as stop:
            training.run(trainer, keys, interrupt, checkpoint=spec(tmp_path, env, every=10))
    assert stop.value.exit_code == 130 and stop.value.chunk == 2 and checkpoint.latest_step(tmp_path) == 2
    assert training.stop_requested() is None and signal.getsignal(signal.SIGINT) is before
    with pytest.raises(SystemExit) as e, runs.exit_codes():
        raise stop.value
    assert e.value.code == 130


# ------------------------------------------------------------------ metrics log

def test_metrics_log_lines_and_truncate_on_resume(tiny, reference, tmp_path):
    env, trainer, keys = tiny
    _, _, metrics = reference
    log = runs.MetricsLog(tmp_path, "tiny", episodes_per_chunk=4, env_steps_per_chunk=24)
    for i in range(CHUNKS):
        log.append(i, jax.tree.map(lambda x, i=i: x[:, i], metrics))
    other = runs.MetricsLog(tmp_path, "other", 4, 24)
    other.append(0, jax.tree.map(lambda x: x[:, 0], metrics))
    lines = runs.read_metrics(tmp_path)
    mine = [r for r in lines if r["method"] == "tiny"]
    assert [r["chunk"] for r in mine] == list(range(1, CHUNKS + 1))
    assert [r["episodes"] for r in mine] == [4 * (i + 1) for i in range(CHUNKS)]
    np.testing.assert_allclose([r["eval_success_per_seed"] for r in mine], np.asarray(metrics["eval_success"]).T)
    r = mine[-1]
    assert {"env_steps", "eval_success_mean", "eval_success_std", "train_return_mean", "k_mean", "wall_s",
            "train_hid_loss", "train_td_loss"} <= set(r)
    assert r["k_mean"] == float(np.asarray(metrics["train"]["k"])[:, -1, -1].mean())
    # resuming at chunk 4 drops this method's lines after it, keeps the others, carries wall time on
    resumed = runs.MetricsLog(tmp_path, "tiny", 4, 24)
    resumed.truncate(4)
    assert resumed.restored_wall_s == [r["wall_s"] for r in mine[:4]]
    assert [(r["method"], r["chunk"]) for r in runs.read_metrics(tmp_path)] == \
        [("tiny", c) for c in range(1, 5)] + [("other", 1)]
    rec = resumed.append(4, jax.tree.map(lambda x: x[:, 4], metrics))
    assert rec["wall_s"] >= mine[3]["wall_s"]
    csv = (tmp_path / "metrics.csv").read_text().splitlines()
    assert csv[0].split(",") == list(runs.CSV_COLUMNS) and len(csv) == 1 + 6


# ------------------------------------------------------------------ run folders and CLI

def test_run_dir_rules(tmp_path, capsys):
    run = tmp_path / "run"
    assert runs.prepare_run_dir(str(run), overwrite=False) == run
    runs.save_config(run, {"seeds": 2})
    with pytest.raises(SystemExit) as e:
        runs.prepare_run_dir(str(run), overwrite=False)
    assert e.value.code == 2 and "--resume" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        runs.prepare_run_dir(str(run), overwrite=True, resume=True)
    assert e.value.code == 2 and "exclude each other" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        runs.prepare_run_dir(str(run), overwrite=False, resume=True)
    assert e.value.code == 2 and "no checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        runs.prepare_run_dir(str(tmp_path / "nothing"), overwrite=False, resume=True)
    assert e.value.code == 2 and "not a run folder" in capsys.readouterr().err
    step = runs.checkpoint_dir(run, "PCHID 5/x") / "3"
    step.mkdir(parents=True)
    assert step.parent.name == "PCHID_5_x"
    assert runs.prepare_run_dir(str(run), overwrite=False, resume=True) == run
    (run / "metrics.jsonl").write_text("{}\n")
    (run / "keep.txt").write_text("mine")
    runs.prepare_run_dir(str(run), overwrite=True)
    assert not (run / "checkpoints").exists() and not (run / "metrics.jsonl").exists()
    assert not (run / "config.json").exists()
    assert (run / "keep.txt").exists()  # --overwrite deletes only what the project writes
    with pytest.raises(SystemExit) as e:
        runs.prepare_run_dir(str(tmp_path / "sweep[1]"), overwrite=False)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "sweep[1] holds [ ]: orbax-checkpoint globs" in err and not (tmp_path / "sweep[1]").exists()
    with pytest.raises(SystemExit) as e, runs.exit_codes():
        raise CheckpointError("broken")
    assert e.value.code == 2 and "error: broken" in capsys.readouterr().err


def test_progress_skips_resumed_chunks(capsys):
    with runs.Progress(10, "m") as progress:
        progress.skip(4, description="m")
        progress.advance("eval success 0.50", description="m")
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("[5/10") and "eval success 0.50" in line


@dataclasses.dataclass(frozen=True)
class Job:
    out: str = cli.field("runs/job", "run folder")
    overwrite: bool = cli.field(False, "start afresh")
    resume: str = cli.field("", "run folder to continue")
    steps: int = cli.field(10, "steps")
    envs: int = cli.field(4, "envs")
    env: str = cli.field("BitFlip", "environment")
    sizes: Tuple[int, ...] = cli.field((1, 2), "sizes")
    preset: str = cli.field("paper", "set by --preset")

    def validate(self):
        cli.require_positive(self, "steps", "envs")
        cli.require_choice(self, "env", envs.names())


PRESETS = {"paper": {}, "quick": {"steps": 3}}


def test_cli_resume_reads_the_saved_config(tmp_path, capsys):
    run = tmp_path / "job"
    first = cli.parse_config(Job, PRESETS, ["--preset", "quick", "--out", str(run), "--overwrite", "true",
                                            "--sizes", "4,5"])
    runs.prepare_run_dir(first.out, first.overwrite)
    runs.save_config(run, first)
    resumed = cli.parse_config(Job, PRESETS, ["--resume", str(run)])
    assert resumed == dataclasses.replace(first, resume=str(run), overwrite=False)
    assert cli.parse_config(Job, PRESETS, ["--resume", str(run), "--envs", "8"]).envs == 8
    for argv, word in [(["--resume", str(run), "--overwrite", "true"], "--overwrite"),
                       (["--resume", str(run), "--preset", "paper"], "--preset"),
                       (["--resume", str(run), "--out", "elsewhere"], "--out"),
                       (["--resume", str(tmp_path / "missing")], "--resume"),
                       (["--steps", "-3"], "--steps"), (["--envs", "0"], "--envs"), (["--env", "Chess"], "--env")]:
        with pytest.raises(SystemExit) as e:
            cli.parse_config(Job, PRESETS, argv)
        assert e.value.code == 2, argv
        assert word in capsys.readouterr().err, argv
    (run / "config.json").write_text(json.dumps({**json.loads((run / "config.json").read_text()), "frames": 1}))
    with pytest.raises(SystemExit) as e:
        cli.parse_config(Job, PRESETS, ["--resume", str(run)])
    assert e.value.code == 2 and "frames" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--a-b and --c exclude each other"):
        cli.require_exclusive(type("C", (), {"a_b": 1, "c": 1})(), "a_b", "c")


# ------------------------------------------------------------------ plots

def test_write_outputs_saves_the_numbers_before_drawing(tiny, reference, tmp_path, monkeypatch):
    """A run killed while matplotlib draws (a job's time limit) still has summary.json and curves.json."""
    env, trainer, _ = tiny
    _, _, metrics = reference
    results = {"tiny": common.summarise(env, trainer.config, metrics, 1.0, 1)}
    figures = {"Fig X": {"file": "figx.png", "metric": "eval_success", "methods": ["tiny"]}}
    on_disk = []
    monkeypatch.setattr(runs, "plot_curves", lambda path, *rest: on_disk.append(
        sorted(p.name for p in tmp_path.iterdir())))
    summary = common.write_outputs(tmp_path, "tinyexp", {"seeds": 2, "seed": 0}, results, 1.0, figures)
    assert on_disk == [["curves.json", "summary.json"]]
    assert json.loads((tmp_path / "summary.json").read_text())["methods"]["tiny"]["success_per_seed"] == \
        summary["methods"]["tiny"]["success_per_seed"]


def test_plot_cli_pools_run_folders(tiny, reference, tmp_path, capsys, monkeypatch):
    env, trainer, _ = tiny
    _, _, metrics = reference
    # "Fig X" names no metric: its y label must come from curves.json, not from the title
    figures = {"Fig X": {"file": "figx.png", "metric": "eval_success", "methods": ["tiny", "half"]},
               "Fig Y: return": {"file": "figy.png", "metric": "train_return", "methods": ["tiny"], "smooth": 2}}
    dirs = []
    for name, sl in (("a", slice(0, 1)), ("b", slice(1, 2))):  # the two seeds as two run folders
        d = tmp_path / name
        d.mkdir()
        part = jax.tree.map(lambda x: x[sl], metrics)
        results = {"tiny": common.summarise(env, trainer.config, part, 1.0, 1)}
        (d / "methods").mkdir()
        runs.write_json(d / "methods" / "tiny.json", results["tiny"])
        common.write_outputs(d, "tinyexp", {"seeds": 1, "seed": 0}, results, 1.0, figures)
        dirs.append(d)
    live = runs.MetricsLog(dirs[0], "live only", 4, 24)  # a method still training: only metrics.jsonl
    live.append(0, jax.tree.map(lambda x: x[:, 0], metrics))
    drawn, plot_curves = {}, runs.plot_curves

    def recording_plot_curves(path, title, xlabel, ylabel, *rest):
        drawn[title] = (xlabel, ylabel)
        plot_curves(path, title, xlabel, ylabel, *rest)

    monkeypatch.setattr(runs, "plot_curves", recording_plot_curves)
    out = plot.main([str(d) for d in dirs] + ["--out", str(tmp_path / "plots")])
    for f in ("fig_x.png", "fig_y_return.png", "eval_success.png", "results.md"):
        assert (tmp_path / "plots" / f).stat().st_size > 0, f
    assert drawn["Fig X"] == ("episodes", "success rate") and drawn["Fig Y: return"] == ("episodes", "episode return")
    printed = capsys.readouterr()
    # both folders ran "tiny" from base seed 0: the same seeds would be pooled twice
    assert "folders of 'tiny' share a base --seed" in printed.err
    table = (tmp_path / "plots" / "results.md").read_text()
    final = np.asarray(metrics["eval_success"])[:, -1]
    assert "| method | seeds | final eval success |" in table
    # pooled over both folders, each seed's final success beside the mean
    assert f"| tiny | 2 | {final.mean():.3f} ± {final.std():.3f} | {final[0]:.3f} / {final[1]:.3f} |" in table
    assert "| live only | 2 |" in table and table in printed.out
    assert out["plots"]
    # folders of different methods may share a base seed: no warning
    summary = json.loads((dirs[1] / "summary.json").read_text())
    summary["methods"] = {"other": summary["methods"].pop("tiny")}
    (dirs[1] / "summary.json").write_text(json.dumps(summary))
    (dirs[1] / "methods" / "tiny.json").rename(dirs[1] / "methods" / "other.json")
    plot.main([str(d) for d in dirs] + ["--out", str(tmp_path / "plots2")])
    assert "share a base --seed" not in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        (tmp_path / "notarun").mkdir()
        plot.main([str(tmp_path / "notarun")])
    assert e.value.code == 2


def test_plot_table_pools_hid_pairs_kept_by_seeds(tmp_path):
    """Two folders of one method, 1 and 3 seeds: the pairs kept per k are the seed-weighted mean,
    the per-seed successes the seeds of both folders in order."""
    def run(name, per_seed, kept):
        info = {"seeds": len(per_seed), "accepted_per_k": kept, "env_steps": 100, "wall_clock_s": 1.0,
                "curves": {"episodes": [10], "eval_success_per_seed": [[x] for x in per_seed]}}
        return {"dir": tmp_path / name, "summary": {"methods": {"M": info}}, "methods": {"M": info}, "live": {}}

    rows = plot.table_rows([run("a", [0.5], [10.0, 4.0]), run("b", [0.1, 0.2, 0.3], [30.0, 8.0])])
    assert rows[0]["success_per_seed"] == [0.5, 0.1, 0.2, 0.3]
    np.testing.assert_allclose(rows[0]["accepted_per_k"], [25.0, 7.0])
    assert "| 0.500 / 0.100 / 0.200 / 0.300 |" in plot.markdown_table("x", rows)
    assert "| 25 / 7 |" in plot.markdown_table("x", rows)


def test_pooled_mean_std_equals_all_seeds():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 5)), rng.normal(size=(2, 5))
    mean, std = plot.pool([(a.mean(0), a.std(0), 3), (b.mean(0), b.std(0), 2)])
    both = np.concatenate([a, b])
    np.testing.assert_allclose(mean, both.mean(0))
    np.testing.assert_allclose(std, both.std(0))


# ------------------------------------------------------------------ real subprocesses

@pytest.fixture(scope="module")
def job_env(tmp_path_factory):
    """Environment of the subprocess jobs: CPU, and one compilation cache shared by all of them."""
    cache = tmp_path_factory.mktemp("jax_cache")
    return {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT), "JAX_COMPILATION_CACHE_DIR": str(cache),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


def start_job(run_dir, job_env, *args):
    return subprocess.Popen([sys.executable, "-m", "tests.resume_job", str(run_dir), *args], cwd=ROOT, env=job_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_line(proc, text, timeout=240):
    deadline, seen = time.time() + timeout, []
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line.strip())
        if line.strip() == text:
            return seen
    proc.kill()
    raise AssertionError(f"no {text!r} from the job; it printed {seen}; stderr: {proc.stderr.read()[-2000:]}")


def finish(proc, timeout=240):
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def assert_log_complete(run_dir):
    chunks = [r["chunk"] for r in runs.read_metrics(run_dir)]
    assert chunks == list(range(1, CHUNKS + 1)), chunks  # every evaluation point once, in order


def test_sigterm_saves_exits_143_and_resume_matches(reference, tmp_path, job_env):
    proc = start_job(tmp_path, job_env, "--chunks", str(CHUNKS), "--chunk-sleep", "1.5")
    wait_for_line(proc, "chunk 2")
    proc.send_signal(signal.SIGTERM)  # lands while the host sleeps after chunk 2
    rc, out, err = finish(proc)
    assert rc == 143, (out, err)
    assert "interrupted: stopped by SIGTERM after chunk 2; checkpoint saved" in out
    assert checkpoint.latest_step(tmp_path / "ckpt") == 2 and not (tmp_path / "result.npz").exists()
    rc, out, err = finish(start_job(tmp_path, job_env, "--resume"))
    assert rc == 0 and "resumed from chunk 2" in out and "done" in out, (out, err)
    assert_same(results_of(tmp_path / "result.npz"), reference_npz(reference))  # == the in-process uninterrupted run
    assert_log_complete(tmp_path)


def test_kill_9_loses_at_most_the_work_since_the_last_checkpoint(reference, tmp_path, job_env):
    proc = start_job(tmp_path, job_env, "--chunks", str(CHUNKS), "--every", "2", "--chunk-sleep", "1.0")
    wait_for_line(proc, "chunk 3")  # chunk 3 is done and logged, its checkpoint is not due (every 2)
    deadline = time.time() + 60
    while checkpoint.latest_step(tmp_path / "ckpt") is None and time.time() < deadline:
        time.sleep(0.05)
    proc.kill()  # SIGKILL: no handler runs
    proc.communicate(timeout=60)
    at_kill = checkpoint.latest_step(tmp_path / "ckpt")
    assert at_kill == 2
    assert [r["chunk"] for r in runs.read_metrics(tmp_path)] == [1, 2, 3]
    rc, out, err = finish(start_job(tmp_path, job_env, "--resume"))
    assert rc == 0 and f"resumed from chunk {at_kill}" in out, (out, err)
    assert [line for line in out.splitlines() if line.startswith("chunk")] == \
        [f"chunk {i}" for i in range(at_kill + 1, CHUNKS + 1)]
    assert_same(results_of(tmp_path / "result.npz"), reference_npz(reference))
    assert_log_complete(tmp_path)  # chunk 3's line from before the kill is not duplicated


def test_resume_without_checkpoint_exits_2(tmp_path, job_env):
    rc, out, err = finish(start_job(tmp_path / "fresh", job_env, "--resume"))
    assert rc == 2 and "nothing to resume" in err, (out, err)


def test_tree_digest_hashes_arrays_keys_and_plain_values():
    from hid_jax.checkpoint import tree_digest

    a = tree_digest({"x": np.arange(3), "k": jax.random.key(0), "tag": "eval key", "n": 3})
    assert a == tree_digest({"x": np.arange(3), "k": jax.random.key(0), "tag": "eval key", "n": 3})
    assert a != tree_digest({"x": np.arange(3), "k": jax.random.key(0), "tag": "other", "n": 3})
    assert a != tree_digest({"x": np.arange(3), "k": jax.random.key(1), "tag": "eval key", "n": 3})
