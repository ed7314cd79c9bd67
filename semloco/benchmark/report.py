"""Reporting the benchmark: the paper-layout table, JSON/CSV/PNG outputs, and merging runs.

:func:`write_results` writes one evaluation's files; :func:`merge_results` joins evaluations run
separately under the same protocol into the files one joint run would have written.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict
from pathlib import Path

from semloco.benchmark.metrics import HARM_METRICS, OUTCOMES, TrialRecords
from semloco.benchmark.protocol import density_key
from semloco.benchmark.runner import Evaluation
from semloco.versions import package_versions

# ------------------------------------------------------------------------------ reporting
TABLE_METRICS = (("D", "D (m)", "{:.2f}"), ("S", "S (%)", "{:.1f}"), ("C", "C (%)", "{:.1f}"))
HARM_TABLE_METRICS = (("displaced", "moved", "{:.1f}"), ("displaced_weighted", "φ·moved", "{:.1f}"))
"""Harm columns of the printed table (objects displaced > 1 cm per trial, fragility-weighted),
shown when some cell has them (movable obstacles)."""


def _has_harm(summaries: dict[str, dict[str, dict]]) -> bool:
    return any(isinstance(s.get("displaced"), float) and math.isfinite(s["displaced"])
               for per_density in summaries.values() for s in per_density.values())


def format_table(summaries: dict[str, dict[str, dict]], densities: tuple[float, ...]) -> str:
    """The paper's layout: rows = policies, column groups = densities, each D / S / C, and the
    harm to the scene (objects moved per trial, plain and fragility-weighted) with movable
    obstacles."""
    metrics = TABLE_METRICS + (HARM_TABLE_METRICS if _has_harm(summaries) else ())
    name_w = max([len("Policy")] + [len(p) for p in summaries])
    cell_w = 8
    group_w = cell_w * len(metrics)
    line1 = " " * name_w + " | " + " | ".join(f"{density_key(d) + ' obstacles/m²':^{group_w}}" for d in densities)
    line2 = f"{'Policy':<{name_w}} | " + " | ".join(
        "".join(f"{label:>{cell_w}}" for _, label, _ in metrics) for _ in densities)
    rows = [line1, line2, "-" * len(line2)]
    for name, per_density in summaries.items():
        cells = []
        for d in densities:
            s = per_density.get(density_key(d), {})
            cells.append("".join(f"{_fmt(s.get(k), fmt):>{cell_w}}" for k, _, fmt in metrics))
        rows.append(f"{name:<{name_w}} | " + " | ".join(cells))
    return "\n".join(rows)


def _fmt(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return fmt.format(value)


def _json_ready(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v) for v in obj]
    return obj


CSV_COLUMNS = ("D", "S", "C", "C_weighted", "leg_contact", "trunk_contact") + HARM_METRICS
"""Summary columns of ``results.csv`` (value, low, high); harm columns are empty for static or
virtual obstacles and for evaluations written before they existed."""
VERSIONS_KEY = "versions"
"""Entry of ``protocol.json`` holding :func:`semloco.versions.package_versions` of the run (a merge
of runs on one stack keeps it once, of runs on several stacks keeps each folder's)."""


def write_results(result: Evaluation, out: Path, plot: bool = True) -> dict[str, Path]:
    """``results.json``, ``results.csv``, ``trials.csv``, ``protocol.json`` and (``plot``) ``results.png``.

    Also for an unfinished evaluation (the cells done so far), as the benchmark does after each cell.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = ("results.json", "results.csv", "trials.csv", "protocol.json") + (("results.png",) if plot else ())
    paths = {name: out / name for name in names}
    paths["results.json"].write_text(json.dumps(_json_ready(result.summaries), indent=1))
    protocol = {**_json_ready(asdict(result.protocol)), VERSIONS_KEY: package_versions()}
    paths["protocol.json"].write_text(json.dumps(protocol, indent=1))
    _write_summary_csv(result.summaries, paths["results.csv"])
    with open(paths["trials.csv"], "w", newline="") as f:
        w = csv.writer(f)
        fields_ = list(TrialRecords.empty(0).as_dict())
        w.writerow(["policy", "density"] + fields_)
        for name, per_density in result.records.items():
            for key, rec in per_density.items():
                cols = rec.as_dict()
                for i in range(len(rec)):
                    vals = [cols[c][i] for c in fields_]
                    vals[fields_.index("outcome")] = OUTCOMES[vals[fields_.index("outcome")]]
                    w.writerow([name, key] + [_csv(v) for v in vals])
    if plot:
        plot_results(result.summaries, result.protocol.densities, paths["results.png"])
    return paths


def _write_summary_csv(summaries: dict[str, dict[str, dict]], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        header = ["policy", "density"]
        for c in CSV_COLUMNS:
            header += [c, f"{c}_low", f"{c}_high"]
        header += ["trials", "footsteps", "colliding_footsteps", "mean_duration_s"]
        header += [f"outcome_{o}" for o in OUTCOMES]
        w.writerow(header)
        for name, per_density in summaries.items():
            for key, s in per_density.items():
                row = [name, key]
                for c in CSV_COLUMNS:
                    v, ci = s.get(c), s.get(f"{c}_ci") or [None, None]
                    row += [_csv(v), _csv(ci[0]), _csv(ci[1])]
                row += [s["trials"], s["footsteps"], s["colliding_footsteps"], _csv(s["mean_duration_s"])]
                row += [_csv(s["outcomes"][o]) for o in OUTCOMES]
                w.writerow(row)


def merge_results(dirs: list[Path], out: Path, renames: list[dict[str, str]] | None = None
                  ) -> dict[str, dict[str, dict]]:
    """Combine the outputs of several evaluations run under the same protocol into ``out``.

    Each of ``dirs`` holds what :func:`write_results` wrote; ``renames[i]`` maps policy names of
    ``dirs[i]`` to new ones (two checkpoints both evaluated as ``ours``). Trials are deterministic
    per (policy, layout), so policies evaluated in separate runs compare as if run together, and a
    policy found in several folders with identical results (a baseline evaluated each time) is
    kept once. Raises ``ValueError`` when the protocols differ (naming the fields) or one name
    carries different results. Writes ``results.json``, ``results.csv``, ``trials.csv``,
    ``protocol.json`` and ``results.png``.
    """
    dirs = [Path(d) for d in dirs]
    renames = renames if renames is not None else [{} for _ in dirs]
    if len(dirs) < 2:
        raise ValueError("merge: give at least two evaluation folders")
    if len(renames) != len(dirs):
        raise ValueError(f"merge: {len(renames)} renames for {len(dirs)} folders")
    protocol, summaries, trial_rows, trial_header = None, {}, [], None
    versions: dict[str, dict] = {}
    for d, rename in zip(dirs, renames):
        for name in ("results.json", "protocol.json", "trials.csv"):
            if not (d / name).is_file():
                raise ValueError(f"merge: {d} has no {name} (not an evaluation folder?)")
        this = json.loads((d / "protocol.json").read_text())
        # the package versions are a record, not part of the protocol
        versions[str(d)] = this.pop(VERSIONS_KEY, None)
        if protocol is None:
            protocol = this
        else:
            # a field missing from an older folder has its default, None (fields added later)
            diff = sorted(k for k in set(this) | set(protocol) if this.get(k) != protocol.get(k))
            if diff:
                raise ValueError(f"merge: {d} was evaluated under another protocol (fields differ: {diff})")
        found = json.loads((d / "results.json").read_text())
        for policy, per_density in found.items():
            missing = [density_key(x) for x in this["densities"] if density_key(x) not in per_density]
            if missing:
                raise ValueError(f"merge: {d} is unfinished (policy {policy!r} lacks density {', '.join(missing)}); "
                                 f"rerun its evaluation with the same --out to finish it")
        unknown = sorted(set(rename) - set(found))
        if unknown:
            raise ValueError(f"merge: {d} has no policy {unknown[0]!r} to rename (it has {sorted(found)})")
        kept = set()
        for policy, per_density in found.items():
            name = rename.get(policy, policy)
            if name in summaries:
                if summaries[name] != per_density:
                    raise ValueError(f"merge: policy {name!r} has different results in two folders; "
                                     f"rename one (DIR:{policy}=NEW)")
                continue
            summaries[name] = per_density
            kept.add(policy)
        with open(d / "trials.csv", newline="") as f:
            rows = list(csv.reader(f))
        trial_header = trial_header or rows[0]
        trial_rows += [[rename.get(r[0], r[0])] + r[1:] for r in rows[1:] if r[0] in kept]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(summaries, indent=1))
    distinct = {json.dumps(v, sort_keys=True) for v in versions.values()}
    protocol[VERSIONS_KEY] = next(iter(versions.values())) if len(distinct) == 1 else versions
    (out / "protocol.json").write_text(json.dumps(protocol, indent=1))
    _write_summary_csv(summaries, out / "results.csv")
    with open(out / "trials.csv", "w", newline="") as f:
        csv.writer(f).writerows([trial_header] + trial_rows)
    plot_results(summaries, tuple(protocol["densities"]), out / "results.png")
    return summaries


def parse_merge_spec(spec: str) -> tuple[Path, dict[str, str]]:
    """``"DIR"`` or ``"DIR:OLD=NEW[,OLD=NEW...]"`` → (folder, renames)."""
    folder, sep, rest = spec.partition(":")
    renames = {}
    if sep:
        for item in rest.split(","):
            old, eq, new = item.partition("=")
            if not eq or not old or not new:
                raise ValueError(f"merge: {spec!r}: a rename is OLD=NEW, got {item!r}")
            renames[old] = new
    return Path(folder), renames


def _csv(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return v


def plot_results(summaries: dict[str, dict[str, dict]], densities: tuple[float, ...], path: Path) -> None:
    """Grouped bars of D, S and C per density, one bar per policy, 95 % intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(summaries)
    panels = TABLE_METRICS + ((("displaced", "objects moved > 1 cm / trial", ""),) if _has_harm(summaries) else ())
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.6), constrained_layout=True)
    x = np.arange(len(densities))
    width = 0.8 / max(1, len(names))
    for ax, (metric, label, _) in zip(axes, panels):
        for j, name in enumerate(names):
            vals, lo, hi = [], [], []
            for d in densities:
                s = summaries[name][density_key(d)]
                v = s.get(metric)
                ok = v is not None and math.isfinite(v)
                vals.append(v if ok else 0.0)
                lo.append(max(0.0, v - s[f"{metric}_ci"][0]) if ok else 0.0)
                hi.append(max(0.0, s[f"{metric}_ci"][1] - v) if ok else 0.0)
            pos = x + (j - (len(names) - 1) / 2) * width
            ax.bar(pos, vals, width, yerr=[lo, hi], capsize=2, label=name)
            for xp, d in zip(pos, densities):
                v = summaries[name][density_key(d)].get(metric)
                if v is None or not math.isfinite(v):
                    ax.text(xp, 0, "n/a", ha="center", va="bottom", fontsize=7)
        if metric != "D":
            ax.set_ylim(0, 105 if metric == "S" else None)
        ax.set_xticks(x, [density_key(d) for d in densities])
        ax.set_xlabel("obstacles / m²")
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Track benchmark (95 % intervals)")
    fig.savefig(path, dpi=120)
    plt.close(fig)


