"""Experiment conventions: typed CLI with presets, exit code 2 on bad input, run folders, summary.json schema."""

import dataclasses
import json
import subprocess
import sys
from typing import Tuple

import numpy as np
import pytest

from experiments import bitflip, gridworld
from experiments import common as experiments_common  # tests name their argv lists common
from hid_jax.cli import field, parse_config


@dataclasses.dataclass(frozen=True)
class Toy:
    steps: int = field(10, "number of steps")
    rate: float = field(0.5, "a rate")
    name: str = field("a", "a name")
    flag: bool = field(False, "a flag")
    sizes: Tuple[int, ...] = field((1, 2), "sizes")

    def validate(self):
        if self.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {self.steps}")

PRESETS = {"paper": {}, "quick": {"steps": 3, "name": "q"}}


def test_cli_presets_and_overrides():
    assert parse_config(Toy, PRESETS, []) == Toy()
    assert parse_config(Toy, PRESETS, ["--preset", "quick"]) == Toy(steps=3, name="q")
    assert parse_config(Toy, PRESETS, ["--preset", "quick", "--steps", "7", "--flag", "true", "--sizes", "4,5"]) == \
        Toy(steps=7, name="q", flag=True, sizes=(4, 5))
    # a bool option alone means true, and still takes an explicit value
    assert parse_config(Toy, PRESETS, ["--flag"]) == Toy(flag=True)
    assert parse_config(Toy, PRESETS, ["--flag", "--steps", "4"]) == Toy(flag=True, steps=4)
    assert parse_config(Toy, PRESETS, ["--flag", "off"]) == Toy(flag=False)


@pytest.mark.parametrize("argv, word", [(["--steps", "0"], "--steps"), (["--steps", "x"], "--steps"),
                                        (["--flag", "maybe"], "--flag"), (["--preset", "huge"], "--preset"),
                                        (["--unknown", "1"], "--unknown")])
def test_cli_bad_values_exit_2_naming_the_option(argv, word, capsys):
    with pytest.raises(SystemExit) as e:
        parse_config(Toy, PRESETS, argv)
    assert e.value.code == 2
    assert word in capsys.readouterr().err


def test_help_lists_every_option_with_default(capsys):
    with pytest.raises(SystemExit) as e:
        parse_config(gridworld.GridWorldExperiment, gridworld.PRESETS, ["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for f in dataclasses.fields(gridworld.GridWorldExperiment):
        if f.name != "preset":
            assert "--" + f.name.replace("_", "-") in out
    assert "(default: 500)" in out and "quick=" in out


@pytest.mark.parametrize("argv, word", [(["--methods", "nonsense"], "nonsense"), (["--episodes", "-5"], "episodes"),
                                        (["--methods", "DQN[nope=1]"], "nope"), (["--methods", "DQN[epsilon=2.0]"], "epsilon"),
                                        (["--size", "3"], "size"), (["--hid-batch-size", "0"], "hid-batch-size"),
                                        (["--hid-lr", "0"], "hid-lr"), (["--average-outputs", "mean"], "average-outputs")])
def test_gridworld_rejects_bad_options_before_compiling(argv, word):
    proc = subprocess.run([sys.executable, "-m", "experiments.gridworld", *argv], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and word in proc.stderr


def test_bitflip_run_folder_and_summary_schema(tmp_path):
    out = tmp_path / "run"
    summary = bitflip.main(["--preset", "quick", "--n-bits", "4", "--frames", "640", "--eval-every", "5",
                            "--methods", "HER,ID", "--seeds", "2", "--out", str(out)])
    data = json.loads((out / "summary.json").read_text())
    assert data == json.loads(json.dumps(summary))
    assert {"experiment", "config", "device", "jax_version", "wall_clock_s", "methods"} <= set(data)
    assert data["experiment"] == "bitflip" and set(data["methods"]) == {"HER", "ID"}
    for r in data["methods"].values():
        assert {"success_mean", "success_std", "seeds", "env_steps"} <= set(r)
        assert r["seeds"] == 2 and 0.0 <= r["success_mean"] <= 1.0
        assert len(r["success_per_seed"]) == 2 and np.isclose(np.mean(r["success_per_seed"]), r["success_mean"])
    assert (out / "fig1a_bitflip.png").stat().st_size > 0
    her = json.loads((out / "methods" / "HER.json").read_text())
    assert data["methods"]["HER"]["success_per_seed"] == [s[-1] for s in her["curves"]["eval_success_per_seed"]]
    # a non-empty run folder is never silently reused
    with pytest.raises(SystemExit) as e:
        bitflip.main(["--preset", "quick", "--n-bits", "4", "--out", str(out)])
    assert e.value.code == 2


def test_bitflip_resume_continues_to_the_same_result(tmp_path):
    """An experiment run of N chunks, resumed with a 2N budget, ends as a 2N run from the start:
    same curves, same summary numbers, each chunk once in metrics.jsonl; config.json beside it.
    The resume compiles apart (``--compile-apart``), which changes no number."""
    common = ["--preset", "quick", "--n-bits", "4", "--eval-every", "5", "--methods", "HER,HER+0.10ID",
              "--seeds", "2", "--checkpoint-every", "1"]
    # 16 envs x 7-step episodes x 5 iterations = 560 env steps per chunk: 1 chunk, resumed to 2
    full = bitflip.main(common + ["--frames", "1120", "--out", str(tmp_path / "full")])
    part = bitflip.main(common + ["--frames", "560", "--out", str(tmp_path / "part")])
    assert json.loads((tmp_path / "part" / "config.json").read_text())["frames"] == 560
    assert part["methods"]["HER"]["env_steps"] * 2 == full["methods"]["HER"]["env_steps"]
    resumed = bitflip.main(["--resume", str(tmp_path / "part"), "--frames", "1120", "--compile-apart", "true"])
    assert json.loads((tmp_path / "part" / "config.json").read_text())["compile_apart"] is True
    for name, r in full["methods"].items():
        for key in ("success_mean", "return_last100_mean", "env_steps"):
            assert resumed["methods"][name][key] == r[key], (name, key)
    curves = lambda d: json.loads((tmp_path / d / "curves.json").read_text())
    assert curves("part") == curves("full")
    lines = [json.loads(l) for l in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    for name in full["methods"]:
        assert sorted(l["chunk"] for l in lines if l["method"] == name) == [1, 2]
        # the restored chunk keeps its wall-clock (time-to-success after a resume), the new one follows it
        wall = json.loads((tmp_path / "part" / "methods" / f"{name}.json").read_text())["curves"]["wall_clock_s"]
        logged = [l["wall_s"] for l in sorted(lines, key=lambda l: l["chunk"]) if l["method"] == name]
        assert wall[0] == logged[0] and logged[0] < wall[1] == pytest.approx(logged[1], abs=1.0)
    # --resume with --overwrite, or a folder without a run, exits 2 before compiling
    for argv in (["--resume", str(tmp_path / "part"), "--overwrite", "true"], ["--resume", str(tmp_path / "none")]):
        with pytest.raises(SystemExit) as e:
            bitflip.main(argv)
        assert e.value.code == 2


def test_bitflip_vmapped_methods_match_separate_runs_and_resume(tmp_path):
    """Two HER+wID weights train as one program (--vmap-methods, the default): the numbers of
    separate runs, the group named in each result, and a resumed group ends as an unbroken one."""
    common = ["--preset", "quick", "--n-bits", "4", "--eval-every", "5", "--methods", "HER+0.01ID,HER+0.10ID",
              "--seeds", "2", "--checkpoint-every", "1"]
    alone = bitflip.main(common + ["--frames", "1120", "--vmap-methods", "false", "--out", str(tmp_path / "alone")])
    full = bitflip.main(common + ["--frames", "1120", "--out", str(tmp_path / "full")])
    for name, r in alone["methods"].items():
        assert "trained_with" not in r
        assert full["methods"][name]["trained_with"] == ["HER+0.01ID", "HER+0.10ID"]
        for key in ("success_mean", "return_last100_mean"):
            assert full["methods"][name][key] == pytest.approx(r[key], abs=1e-4), (name, key)
    assert (tmp_path / "full" / "checkpoints" / "HER+0.01ID_+_HER+0.10ID").is_dir()
    bitflip.main(common + ["--frames", "560", "--out", str(tmp_path / "part")])
    # resuming with the methods grouped otherwise would restart them: refused, exit 2, and the
    # folder's config.json stays as it was (a plain --resume then resumes as saved)
    config_before = (tmp_path / "part" / "config.json").read_text()
    with pytest.raises(SystemExit) as e:
        bitflip.main(["--resume", str(tmp_path / "part"), "--frames", "1120", "--vmap-methods", "false"])
    assert e.value.code == 2
    assert (tmp_path / "part" / "config.json").read_text() == config_before
    assert sorted(p.name for p in (tmp_path / "part").glob("config.json*")) == ["config.json"]
    resumed = bitflip.main(["--resume", str(tmp_path / "part"), "--frames", "1120", "--compile-apart", "true"])
    assert json.loads((tmp_path / "part" / "config.json").read_text())["compile_apart"] is True
    for name, r in full["methods"].items():
        for key in ("success_mean", "return_last100_mean", "env_steps"):
            assert resumed["methods"][name][key] == r[key], (name, key)
    # a --methods variant of HER+0.10ID with the weight 0.01 is HER+0.01ID: it trains with its base
    # as one program and gets HER+0.01ID's numbers, under its own name in the results and the figure
    variant = "HER+0.10ID[hid_weight=0.01]"
    swept = bitflip.main(common + ["--methods", f"HER+0.10ID,{variant}", "--frames", "1120",  # the last --methods wins
                                   "--out", str(tmp_path / "variant")])
    assert swept["methods"][variant]["trained_with"] == ["HER+0.10ID", variant]
    for key in ("success_mean", "return_last100_mean"):
        assert swept["methods"][variant][key] == pytest.approx(alone["methods"]["HER+0.01ID"][key], abs=1e-4), key
    assert (tmp_path / "variant" / "methods" / f"{variant}.json").exists()
    curves = json.loads((tmp_path / "variant" / "curves.json").read_text())
    assert variant in json.dumps(curves)


def test_method_variants_on_the_discrete_experiments():
    """``--methods NAME[field=value;...]`` on GridWorld and BitFlip: the method's config with those
    fields set last (over the experiment's options), refused when malformed or invalid."""
    assert experiments_common.parse_variant("PCHID-5+HER[hid_lr=1e-3; k_max=3]") == ("PCHID-5+HER", {"hid_lr": 1e-3, "k_max": 3})
    assert experiments_common.parse_variant("DQN") == ("DQN", {})
    exp = gridworld.GridWorldExperiment(methods="fig3a,PCHID-5+HER[hid_lr=1e-3],DQN", hid_lr=5e-4)
    assert gridworld.select(exp) == ["DQN", "DQN+HER", "PCHID-1+DQN", "PCHID-1+HER", "PCHID-5+HER",
                                     "PCHID-5+HER[hid_lr=1e-3]"]
    base, variant = (gridworld.method_config(n, exp) for n in ("PCHID-5+HER", "PCHID-5+HER[hid_lr=1e-3]"))
    assert (base.hid_lr, variant.hid_lr) == (5e-4, 1e-3)
    assert dataclasses.replace(variant, hid_lr=5e-4) == base
    assert [[n for n, _ in g] for g in experiments_common.vmap_groups({"b": base, "v": variant})] == [["b", "v"]]
    figures = experiments_common.figures_with_variants(gridworld.FIGURES, gridworld.select(exp))
    assert figures["Fig 3a: comparison"]["methods"][-2:] == ["PCHID-5+HER", "PCHID-5+HER[hid_lr=1e-3]"]
    assert "PCHID-5+HER[hid_lr=1e-3]" not in figures["Fig 3b: TEST functions"]["methods"]
    bits = bitflip.BitFlipExperiment()
    assert bitflip.method_config("HER+0.10ID[hid_weight=0.01]", bits) == bitflip.method_config("HER+0.01ID", bits)
    for bad, match in (("DQN[nope=1]", r"has no field\(s\) \['nope'\]"), ("DQN[epsilon=2.0]", "epsilon"),
                       ("Nope[lr=1.0]", "unknown method 'Nope'"), ("DQN[lr]", "not field=value"),
                       ("DQN[lr=x]", "not a Python literal"), ("DQN[lr=1.0", "not NAME")):
        with pytest.raises(ValueError, match=match):
            gridworld.GridWorldExperiment(methods=bad).validate()
    with pytest.raises(ValueError, match="nope"):
        bitflip.BitFlipExperiment(methods="HER[nope=1]").validate()


def test_gridworld_hid_options_reach_the_method_configs():
    exp = gridworld.GridWorldExperiment(hid_batch_size=128, hid_lr=1e-3, hid_sampling="slots")
    config = gridworld.method_config("PCHID ground truth", exp)
    assert (config.hid_batch_size, config.hid_lr, config.hid_sampling) == (128, 1e-3, "slots")
    with pytest.raises(ValueError, match="--hid-sampling"):
        gridworld.GridWorldExperiment(hid_sampling="k").validate()
    assert (config.batch_size, config.lr) == (32, 1e-3)  # DQN's own settings are untouched
    standardised = gridworld.GridWorldExperiment(average_outputs="standardised")
    assert gridworld.method_config("PCHID-5+HER", standardised).average_outputs == "standardised"
    acting = gridworld.GridWorldExperiment(test_policy="acting")
    assert gridworld.method_config("PCHID-5+HER", acting).test_policy == "acting"
    with pytest.raises(ValueError, match="test-policy"):
        gridworld.GridWorldExperiment(test_policy="q").validate()
    # PCHID's growth rule (Algorithm 1) is an option; its default is the paper's w = 100, 0.03.
    assert (config.k_growth_window, config.k_growth_threshold) == (100, 0.03)
    faster = gridworld.method_config("PCHID-5+HER", gridworld.GridWorldExperiment(k_growth_window=25,
                                                                                  k_growth_threshold=0.1))
    assert (faster.k_growth_window, faster.k_growth_threshold) == (25, 0.1)
    for bad, word in ((dict(k_growth_window=0), "--k-growth-window"), (dict(k_growth_threshold=-1.0), "--k-growth-threshold")):
        with pytest.raises(ValueError, match=word):
            gridworld.GridWorldExperiment(**bad).validate()


def test_gridworld_table_shows_the_paper_only_for_16x16(capsys):
    summary = {"methods": {"DQN+HER": {"success_mean": 0.5, "success_std": 0.1, "final_k_mean": 1.0,
                                       "wall_clock_s": 3.0}}}
    gridworld.print_table(summary, with_paper=True)
    assert " 0.38 " in capsys.readouterr().out
    # a --methods variant is shown beside its base method's value, labelled with the base
    gridworld.print_table({"methods": {"DQN+HER[lr=3e-4]": summary["methods"]["DQN+HER"]}}, with_paper=True)
    assert " 0.38 (DQN+HER) " in capsys.readouterr().out
    assert experiments_common.paper_value({"PEHID": 0.38}, "PEHID[hid_weight=0.1]") == (0.38, "0.38 (PEHID)")
    assert experiments_common.paper_value({"PEHID": 0.38}, "PEHID") == (0.38, "0.38")
    assert experiments_common.paper_value({"PPO": "stays ~0.14"}, "PCHID") == (None, "-")
    gridworld.print_table(summary, with_paper=False)
    row = capsys.readouterr().out.splitlines()[1]
    assert "0.38" not in row and row.split()[4] == "-"


def test_test_quality_pools_counts_where_a_batch_judged_nothing(tmp_path):
    """A TEST's accuracy / recall over iterations with no judged pair: pooled from the counts
    (such an iteration has no ratio; averaging per-iteration ratios would count it as 0)."""
    import numpy as np

    from experiments import common
    from hid_jax import runs

    curves = {"test_correct_per_seed": [[0, 3, 1], [0, 0, 2]], "test_considered_per_seed": [[0, 4, 1], [0, 0, 2]],
              "test_hits_per_seed": [[0, 2, 1], [0, 0, 1]], "test_positives_per_seed": [[0, 2, 1], [0, 0, 2]]}
    acc = common.windowed_test_quality(curves, "test_accuracy", window=2)
    np.testing.assert_allclose(acc, [[np.nan, 3 / 4, 4 / 5], [np.nan, np.nan, 1.0]])
    np.testing.assert_allclose(common.windowed_test_quality(curves, "test_recall", window=1),
                               [[np.nan, 1.0, 1.0], [np.nan, np.nan, 0.5]])
    assert common.windowed_test_quality({}, "test_accuracy", 2) is None
    # the first windows are partial sums: the first iteration's counts are not repeated
    first = {"test_correct_per_seed": [[1, 4]], "test_considered_per_seed": [[2, 4]]}
    np.testing.assert_allclose(common.windowed_test_quality(first, "test_accuracy", window=3), [[1 / 2, 5 / 6]])
    c = common.curve([1, 2, 3], acc)  # seeds without a value are left out; none at all -> None
    assert c["mean"][0] is None and c["std"][0] is None
    assert c["mean"][1] == 0.75 and c["std"][1] == 0.0
    assert np.isclose(c["mean"][2], 0.9) and np.isclose(c["std"][2], 0.1)
    runs.plot_curves(tmp_path / "gap.png", "t", "x", "y", {"m": c})  # None plots as a gap
    assert (tmp_path / "gap.png").stat().st_size > 0

    # the metrics log pools a chunk's counts the same way (seeds, iterations)
    train = {"episode_return": np.zeros((2, 3)), **{k[:-len("_per_seed")]: np.asarray(v, float) for k, v in curves.items()}}
    log = runs.MetricsLog(tmp_path, "m", episodes_per_chunk=3, env_steps_per_chunk=3)
    rec = log.record(0, {"eval_success": np.zeros(2), "train": train})
    assert rec["train_test_accuracy"] == 6 / 7 and rec["train_test_recall"] == 4 / 5
    empty = {**train, "test_considered": np.zeros((2, 3)), "test_correct": np.zeros((2, 3))}
    assert log.record(0, {"eval_success": np.zeros(2), "train": empty})["train_test_accuracy"] is None


def read_tensorboard_scalars(folder) -> dict:
    """Every scalar of the event files under ``folder`` as {tag: [(step, value)]}, and the steps of
    session starts (TensorBoard's purge marks) under "START", read from the TFRecord framing
    (8-byte length, 4-byte CRC, the Event proto, 4-byte CRC) with tensorboardX's own proto: an
    independent reading of what the writer wrote."""
    import struct

    from tensorboardX.proto import event_pb2
    scalars = {}
    for path in sorted(folder.rglob("events.out.tfevents.*")):
        data, at = path.read_bytes(), 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + length])
            at += 12 + length + 4
            for v in event.summary.value:
                scalars.setdefault(v.tag, []).append((event.step, v.simple_value))
            if event.HasField("session_log") and event.session_log.status == event_pb2.SessionLog.START:
                scalars.setdefault("START", []).append(event.step)
    return scalars


def test_tensorboard_gets_one_scalar_per_k_and_per_seed(tmp_path):
    from hid_jax import runs
    # two seeds, three iterations, k_max = 2; the fresh pairs of k = 2 are none: no k2 curve
    train = {"episode_return": np.ones((2, 3)), "hid_fresh_error": np.tile([0.5, 0.0], (2, 3, 1)),
             "hid_fresh_pairs": np.tile([2.0, 0.0], (2, 3, 1))}
    log = runs.MetricsLog(tmp_path, "a b", episodes_per_chunk=4, env_steps_per_chunk=24, tensorboard=True)
    rec = log.append(0, {"eval_success": np.array([0.25, 0.75]), "train": train})
    log.append(1, {"eval_success": np.array([0.5, 1.0]), "train": train})
    assert rec["train_hid_loss_fresh_per_k"] == [0.25, None]
    scalars = read_tensorboard_scalars(tmp_path / "tb")
    assert scalars["eval_success_per_seed/seed0"] == [(4, 0.25), (8, 0.5)]
    assert scalars["eval_success_per_seed/seed1"] == [(4, 0.75), (8, 1.0)]
    assert scalars["eval_success_mean"] == [(4, 0.5), (8, 0.75)]
    assert scalars["train_hid_loss_fresh_per_k/k1"] == [(4, 0.25), (8, 0.25)]
    assert scalars["train_hid_loss_fresh"] == [(4, 0.25), (8, 0.25)]
    assert "train_hid_loss_fresh_per_k/k2" not in scalars and "wall_s" not in scalars
    assert set(scalars) == set(runs.tensorboard_scalars(rec))
    assert rec["train_hid_fresh_pairs_per_k"] == [12.0, 0.0]  # 2 seeds x 3 iterations x 2 pairs
    assert scalars["train_hid_fresh_pairs_per_k/k1"] == [(4, 12.0), (8, 12.0)]
    old_file, = (tmp_path / "tb" / "a_b").iterdir()
    first_wall = min(e.wall_time for e in runs.read_events([old_file]))
    # a resume after chunk 1 whose chunk 2 has no fresh pair at all: chunk 2's stale points go, its
    # k1 curve among them although nothing at step 8 replaces it, and chunk 1's keep their wall time
    resumed = runs.MetricsLog(tmp_path, "a b", episodes_per_chunk=4, env_steps_per_chunk=24, tensorboard=True)
    resumed.truncate(1)
    resumed.append(1, {"eval_success": np.array([0.0, 0.5]), "train": {**train, "hid_fresh_pairs": 0 * train["hid_fresh_pairs"]}})
    new_file, = (tmp_path / "tb" / "a_b").iterdir()
    assert new_file != old_file
    scalars = read_tensorboard_scalars(tmp_path / "tb")
    assert scalars["START"] == [5]  # for a TensorBoard watching live: purge what it had past chunk 1
    assert scalars["eval_success_per_seed/seed0"] == [(4, 0.25), (8, 0.0)]
    assert scalars["train_hid_loss_fresh_per_k/k1"] == [(4, 0.25)]
    assert scalars["train_hid_fresh_pairs_per_k/k1"] == [(4, 12.0), (8, 0.0)]
    assert min(e.wall_time for e in runs.read_events([new_file])) == first_wall


def test_read_events_follows_purges_drops_duplicates_and_stops_at_a_torn_record(tmp_path):
    """What a resume carries over: an older run's purge mark honoured, a crash between writing the new
    file and removing the old one (every event twice) read once, a half-written last record ignored."""
    from tensorboardX.event_file_writer import EventsWriter
    from tensorboardX.proto.event_pb2 import Event, SessionLog
    from tensorboardX.summary import scalar

    from hid_jax import runs

    def write(name, events):
        w = EventsWriter(str(tmp_path / "events"), filename_suffix=name)
        for e in events:
            w.write_event(e)
        w.close()

    def point(step, v, tag="x"):
        return Event(step=step, wall_time=float(step), summary=scalar(tag, v))

    write(".1", [point(4, 1.0), point(8, 2.0), point(8, 5.0, "y")])
    write(".2", [Event(step=5, session_log=SessionLog(status=SessionLog.START)), point(8, 3.0), point(12, 4.0)])
    write(".3", [point(4, 1.0), point(8, 3.0)])  # the same points again
    files = sorted(tmp_path.glob("events.out.tfevents.*"))
    torn = files[-1].read_bytes()
    files[-1].write_bytes(torn + torn[:30])  # a record cut short: its length and 18 of its bytes
    got = [(e.step, v.tag, v.simple_value) for e in runs.read_events(files) for v in e.summary.value]
    assert got == [(4, "x", 1.0), (8, "x", 3.0), (12, "x", 4.0)]
