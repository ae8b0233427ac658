"""Paper-style curves and a results table from run folders.

    python -m experiments.plot RUN_DIR [RUN_DIR ...] [--out DIR]

Reads what the experiments write (``summary.json``, ``curves.json``, ``methods/*.json``,
and ``metrics.jsonl`` for a run still going or stopped early; schema in
:mod:`hid_jax.runs`).  Several run folders of one experiment (e.g. the same methods
run with other base seeds) are pooled: a method's curves become the mean and std over
all their seeds.  Writes, to ``--out`` (default ``FIRST_RUN_DIR/plots``):

* one PNG per figure of ``curves.json`` (mean +- std over seeds, pooled exactly from
  each folder's mean, std and seed count);
* ``eval_success.png``: greedy evaluation success of every method, from per-seed data;
* ``results.md``: a markdown table (final success, mean +- std and per seed, return of the
  last 100 episodes, K, HID pairs kept per k, env steps, wall clock), also printed.

Exit code 2 when a folder is not a run folder.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import Counter
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from hid_jax import runs


def _read_json(path: Path) -> Optional[Any]:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as err:
        raise SystemExit(f"error: cannot read {path}: {err}")


def load_run(run_dir: Path) -> Dict[str, Any]:
    """Everything plottable in one run folder (missing pieces are empty)."""
    summary = _read_json(run_dir / "summary.json") or {}
    curves = _read_json(run_dir / "curves.json") or {}
    # methods/NAME.json is named by runs.safe_name(method): map back through summary.json when we can.
    names = {runs.safe_name(m): m for m in summary.get("methods", {})}
    methods = {}
    for path in sorted((run_dir / "methods").glob("*.json")):
        methods[names.get(path.stem, path.stem)] = _read_json(path)
    live: Dict[str, List[dict]] = {}
    for rec in runs.read_metrics(run_dir):
        live.setdefault(rec["method"], []).append(rec)
    if not (summary or methods or live):
        print(f"error: {run_dir} is not a run folder (no summary.json, methods/ or metrics.jsonl)", file=sys.stderr)
        raise SystemExit(2)
    experiment = summary.get("experiment") or (_read_json(run_dir / "config.json") or {}).get("experiment") \
        or run_dir.name
    return {"dir": run_dir, "experiment": experiment, "summary": summary, "curves": curves, "methods": methods,
            "live": live}


def eval_per_seed(run: Dict[str, Any], method: str) -> Optional[Tuple[List[float], np.ndarray]]:
    """(episodes, success (seeds, points)) of a method: its finished result, else the live log."""
    result = run["methods"].get(method)
    if result is not None and "curves" in result:
        c = result["curves"]
        return list(c["episodes"]), np.asarray(c["eval_success_per_seed"], np.float64)
    recs = run["live"].get(method)
    if recs:
        by_chunk = {r["chunk"]: r for r in recs}  # the last line of a chunk wins
        recs = [by_chunk[k] for k in sorted(by_chunk)]
        return [r["episodes"] for r in recs], np.asarray([r["eval_success_per_seed"] for r in recs]).T
    return None


def pool(parts: Sequence[Tuple[np.ndarray, np.ndarray, int]]) -> Tuple[np.ndarray, np.ndarray]:
    """Mean and std over all seeds from per-group (mean, std, seeds) -- exact for population std."""
    n = np.asarray([p[2] for p in parts], np.float64)
    means = np.stack([np.asarray(p[0], np.float64) for p in parts])
    stds = np.stack([np.asarray(p[1], np.float64) for p in parts])
    w = (n / n.sum()).reshape((-1,) + (1,) * (means.ndim - 1))
    mean = (w * means).sum(0)
    var = (w * (stds ** 2 + means ** 2)).sum(0) - mean ** 2
    return mean, np.sqrt(np.maximum(var, 0.0))


def _seeds(run: Dict[str, Any], method: str) -> int:
    info = run["summary"].get("methods", {}).get(method) or run["methods"].get(method) or {}
    return int(info.get("seeds", 1))


def _label(method: str, run: Dict[str, Any], clash: bool) -> str:
    return f"{method} [{run['dir'].name}]" if clash else method


def figure_lines(group: List[Dict[str, Any]], title: str) -> Dict[str, Dict[str, list]]:
    """One figure of curves.json, pooled over the runs that have it (same x), else kept apart."""
    by_method: Dict[str, List[Tuple[Dict[str, Any], dict]]] = {}
    for run in group:
        for method, line in run["curves"].get(title, {}).items():
            by_method.setdefault(method, []).append((run, line))
    lines = {}
    for method, entries in by_method.items():
        xs = {tuple(line["x"]) for _, line in entries}
        if len(xs) == 1:
            mean, std = pool([(line["mean"], line["std"], _seeds(run, method)) for run, line in entries])
            lines[method] = {"x": list(entries[0][1]["x"]), "mean": mean.tolist(), "std": std.tolist()}
        else:
            for run, line in entries:
                lines[_label(method, run, True)] = line
    return lines


def eval_lines(group: List[Dict[str, Any]]) -> Dict[str, Dict[str, list]]:
    """Greedy evaluation success of every method, pooling seeds across runs with the same x."""
    per: Dict[str, List[Tuple[Dict[str, Any], list, np.ndarray]]] = {}
    for run in group:
        for method in list(run["methods"]) + [m for m in run["live"] if m not in run["methods"]]:
            data = eval_per_seed(run, method)
            if data is not None:
                per.setdefault(method, []).append((run, *data))
    lines = {}
    for method, entries in per.items():
        if len({tuple(x) for _, x, _ in entries}) == 1:
            seeds = np.concatenate([s for _, _, s in entries])
            lines[method] = {"x": list(entries[0][1]), "mean": seeds.mean(0).tolist(), "std": seeds.std(0).tolist()}
        else:
            for run, x, s in entries:
                lines[_label(method, run, True)] = {"x": list(x), "mean": s.mean(0).tolist(), "std": s.std(0).tolist()}
    return lines


def run_methods(run: Dict[str, Any]) -> List[str]:
    """Every method a run folder has: finished (summary.json, methods/) or still training (live log)."""
    return list(dict.fromkeys([*run["summary"].get("methods", {}), *run["methods"], *run["live"]]))


def table_rows(group: List[Dict[str, Any]]) -> List[Dict[str, Any]]:
    """Per method: seeds, final success and last-100 return (pooled), K, env steps, wall clock."""
    methods = list(dict.fromkeys(m for run in group for m in run_methods(run)))
    rows = []
    for method in methods:
        finals, ret, ks, steps, wall, runs_used, kept = [], [], [], [], 0.0, [], []
        for run in group:
            info = run["summary"].get("methods", {}).get(method) or run["methods"].get(method)
            data = eval_per_seed(run, method)
            if data is None and info is None:
                continue
            runs_used.append(run["dir"].name)
            if data is not None:
                finals.append(data[1][:, -1])
            if info:
                if "return_last100_mean" in info:
                    ret.append((np.asarray(info["return_last100_mean"]), np.asarray(info["return_last100_std"]),
                                int(info.get("seeds", 1))))
                if "final_k_mean" in info:
                    ks.append(info["final_k_mean"])
                if "accepted_per_k" in info:
                    kept.append((np.asarray(info["accepted_per_k"], np.float64), int(info.get("seeds", 1))))
                steps.append(info.get("env_steps"))
                wall += float(info.get("wall_clock_s", 0.0))
            elif data is not None:
                recs = run["live"].get(method, [])
                steps.append(recs[-1]["env_steps"] if recs else None)
                ks += [recs[-1]["k_mean"]] if recs and "k_mean" in recs[-1] else []
                wall += float(recs[-1].get("wall_s", 0.0)) if recs else 0.0
        final = np.concatenate(finals) if finals else np.zeros(0)
        row = {"method": method, "runs": runs_used, "seeds": int(final.size),
               "success_mean": float(final.mean()) if final.size else float("nan"),
               "success_std": float(final.std()) if final.size else float("nan"),
               "success_per_seed": final.tolist(),
               "k": float(np.mean(ks)) if ks else None, "env_steps": steps[0] if len(set(steps)) == 1 else steps,
               "wall_clock_s": wall}
        if ret:
            m, s = pool(ret)
            row["return_last100_mean"], row["return_last100_std"] = float(m), float(s)
        if kept and len({len(k) for k, _ in kept}) == 1:  # HID pairs kept per seed, each k: seed-weighted mean
            row["accepted_per_k"] = (sum(k * n for k, n in kept) / sum(n for _, n in kept)).tolist()
        rows.append(row)
    return rows


def markdown_table(experiment: str, rows: List[Dict[str, Any]]) -> str:
    out = [f"### {experiment}", "",
           "| method | seeds | final eval success | per seed | return (last 100) | K | HID pairs kept per seed, k = 1, 2, ... "
           "| env steps | wall s |",
           "|---|---:|---:|---|---:|---:|---|---:|---:|"]
    for r in rows:
        ret = (f"{r['return_last100_mean']:.2f} ± {r['return_last100_std']:.2f}"
               if "return_last100_mean" in r else "-")
        k = f"{r['k']:.1f}" if r["k"] is not None else "-"
        per_seed = " / ".join(f"{x:.3f}" for x in r["success_per_seed"]) or "-"
        kept = " / ".join(f"{x:,.0f}" for x in r["accepted_per_k"]) if "accepted_per_k" in r else "-"
        out.append(f"| {r['method']} | {r['seeds']} | {r['success_mean']:.3f} ± {r['success_std']:.3f} | {per_seed} | "
                   f"{ret} | {k} | {kept} | {r['env_steps']} | {r['wall_clock_s']:.0f} |")
    return "\n".join(out) + "\n"


def axis_labels(group: List[Dict[str, Any]], title: str) -> Tuple[str, str]:
    """(x, y) axis labels of a figure: as stored with its lines in curves.json; for folders written
    before the labels were stored, guessed from the title."""
    for run in group:
        for line in run["curves"].get(title, {}).values():
            if "ylabel" in line:
                return line.get("xlabel", "episodes"), line["ylabel"]
    t = title.lower()
    for word, label in (("accuracy", "TEST accuracy"), ("recall", "TEST recall"), ("success", "success rate"),
                        ("return", "episode return")):
        if word in t:
            return "episodes", label
    return "episodes", "value"


def shared_seed_methods(group: List[Dict[str, Any]]) -> List[str]:
    """Methods found in several folders run with the same base --seed (the same seeds, pooled twice).
    Folders of different methods may share a seed: nothing is pooled across methods."""
    seeds = [(run, run["summary"].get("config", {}).get("seed")) for run in group]
    runs_of = Counter((method, seed) for run, seed in seeds if seed is not None for method in run_methods(run))
    return sorted({method for (method, _), n in runs_of.items() if n > 1})


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_").lower()


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m experiments.plot", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folders (pooled per experiment)")
    parser.add_argument("--out", default=None, help="output folder (default: FIRST_RUN_DIR/plots)")
    args = parser.parse_args(argv)
    dirs = [Path(d) for d in args.run_dirs]
    for d in dirs:
        if not d.is_dir():
            parser.error(f"RUN_DIR {d} does not exist")
    loaded = [load_run(d) for d in dirs]
    out = Path(args.out) if args.out else dirs[0] / "plots"
    out.mkdir(parents=True, exist_ok=True)
    experiments: Dict[str, List[Dict[str, Any]]] = {}
    for run in loaded:
        experiments.setdefault(run["experiment"], []).append(run)
    prefix = len(experiments) > 1
    written, tables = [], []
    for experiment, group in experiments.items():
        for method in shared_seed_methods(group):
            print(f"warning: {experiment}: several run folders of {method!r} share a base --seed; their seeds "
                  f"are pooled as if independent", file=sys.stderr)
        titles: List[str] = []
        for run in group:
            titles += [t for t in run["curves"] if t not in titles]
        for title in titles:
            lines = figure_lines(group, title)
            if lines:
                path = out / ((slug(experiment) + "_" if prefix else "") + slug(title) + ".png")
                runs.plot_curves(path, title, *axis_labels(group, title), lines)
                written.append(path)
        lines = eval_lines(group)
        if lines:
            path = out / ((slug(experiment) + "_" if prefix else "") + "eval_success.png")
            runs.plot_curves(path, f"{experiment}: greedy evaluation success", "episodes", "success rate", lines)
            written.append(path)
        tables.append(markdown_table(experiment, table_rows(group)))
    text = "\n".join(tables)
    (out / "results.md").write_text(text)
    print(text)
    print(f"wrote {len(written)} plots and results.md to {out}")
    return {"plots": [str(p) for p in written], "table": text, "out": str(out)}


if __name__ == "__main__":
    main(sys.argv[1:])
