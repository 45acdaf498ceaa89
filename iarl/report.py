"""`iarl report`: the paper's comparison from a study's results (docs/architecture.md, "Studies").

A study folder holds one folder per (algorithm, seed) pair, `<algo>-s<seed>/`, each with the evaluator's
`eval.jsonl` (one line per evaluated weights version), the learner's `versions.jsonl` (frames trained at each
version) and `episodes.jsonl` (how every training episode ended) and, once the pair is finished, `done.json` and `final_weights.npz`. From them this module computes
the paper's table (Normal-Test collision averaged over the last five evaluations, mean and min-max over seeds,
beside the final IR, R_NT and R_IAT), Figure 3 (R_NT, R_IAT and IR against frames trained, a band over seeds)
and Figure 4 (top-down trajectories of RL, IARL and DAgger on three test scenes, the expert's steps in
another colour). Pure file reading and plotting; the flights of Figure 4 and of the two reference figures
(the untrained policy's IR on five seeds, pi_ref's own IR through G) run here, in this process. Where pairs
have `episodes.jsonl`, the table adds the training-safety rows and Figure 5 draws them against frames.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from iarl import algorithms
from iarl.algorithms import expert_flies_training, policy_mode
from iarl.config import SimConfig, sim_config

# Figure 4's flights live in iarl.report_flights; Flight and fly_trajectories are used from here too
from iarl.report_flights import Flight, draw_scene, fly_trajectories  # noqa: F401

# the paper's Table 1 (Normal-Test collision over the last five evaluations), in its column order
PAPER_ORDER = ("sl", "dagger", "ppo", "iarl-noim", "iarl")
PAPER_LABELS = {
    "sl": "SL",
    "dagger": "DAgger",
    "ppo": "RL",
    "iarl-noim": "IARL (No Imitation)",
    "iarl": "IARL (Imitation)",
    "iarl-replay": "IARL + replay (not the paper's)",
}
PAPER_NT_COLLISION = {"sl": 0.40, "dagger": 0.24, "ppo": 0.225, "iarl-noim": 0.42, "iarl": 0.0}
LAST = 5  # evaluations averaged, as the paper does
METRICS = {  # summary name -> eval.jsonl field
    "nt_collision_last5": "collision_rate_nt",
    "iat_collision_last5": "collision_rate_iat",
    "ir_last5": "ir",
    "r_nt_last5": "r_nt",
    "r_iat_last5": "r_iat",
    "nt_success_last5": "success_rate_nt",
}


@dataclass
class Pair:
    algo: str
    seed: int
    path: Path
    evals: list[dict]  # one per version, sorted by version, the last line kept where a version repeats
    frames_at: dict[int, int] = field(default_factory=dict)  # version -> frames trained
    done: dict | None = None
    final: dict | None = None  # final_eval.json: the final weights' test of several episodes per scene
    # final_eval_sampled.json: the same sampling pi_theta, where the tests fly its mean (the figure beside)
    final_sampled: dict | None = None
    training: dict | None = None  # training_record(episodes.jsonl); None for a run that did not record one

    def frames(self, version: int) -> int | None:
        return self.frames_at.get(version)

    def last(self, n: int = LAST) -> list[dict]:
        return self.evals[-n:]


def read_jsonl(path: Path) -> list[dict]:
    """The lines of a JSON-lines file that parse; none for a missing file."""
    rows = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except ValueError:
                continue  # a line cut by a kill mid-write
    return rows


def last_version(versions_path: Path, default: int = 0) -> int:
    """The newest weights version in a learner's `versions.jsonl`; `default` when it has none."""
    versions = [r["version"] for r in read_jsonl(versions_path) if isinstance(r.get("version"), int)]
    return max(versions, default=default)


def parse_pair_name(name: str) -> tuple[str, int] | None:
    """`iarl-noim-s2` -> ("iarl-noim", 2); None for a folder of another shape."""
    algo, sep, seed = name.rpartition("-s")
    if not sep or not seed.isdigit() or not algo:
        return None
    return algo, int(seed)


def training_record(rows: Sequence[dict]) -> dict | None:
    """What a pair's `episodes.jsonl` (the learner's record of every training episode's end, kept or dropped)
    adds up to: episodes, collisions, steps flown, steps the expert flew, and the rates of each; None for no
    rows."""
    rows = [r for r in rows if isinstance(r.get("steps"), int) and isinstance(r.get("interventions"), int)]
    if not rows:
        return None
    episodes, steps = len(rows), sum(r["steps"] for r in rows)
    collisions = sum(1 for r in rows if r.get("collision"))
    interventions = sum(r["interventions"] for r in rows)
    return {
        "episodes": episodes,
        "collisions": collisions,
        "steps": steps,
        "interventions": interventions,
        "collision_rate": collisions / episodes,
        "ir": interventions / max(1, steps),
        "collisions_per_100k_steps": 1e5 * collisions / max(1, steps),
    }


def load_pair(path: Path) -> Pair | None:
    parsed = parse_pair_name(path.name)
    if parsed is None:
        return None
    by_version: dict[int, dict] = {}
    for row in read_jsonl(path / "eval.jsonl"):
        if isinstance(row.get("version"), int):
            by_version[row["version"]] = row
    frames_at = {0: 0}
    for row in read_jsonl(path / "versions.jsonl"):
        if isinstance(row.get("version"), int) and isinstance(row.get("frames"), int):
            frames_at[row["version"]] = row["frames"]
    done_path = path / "done.json"
    try:
        done = json.loads(done_path.read_text()) if done_path.is_file() else None
    except ValueError:
        done = {}  # unreadable: finished, as the study counts it, its figures unknown
    final, final_sampled = (
        _read_json(path / name) for name in ("final_eval.json", "final_eval_sampled.json")
    )
    evals = [by_version[v] for v in sorted(by_version)]
    training = training_record(read_jsonl(path / "episodes.jsonl"))
    return Pair(
        parsed[0],
        parsed[1],
        path,
        evals,
        frames_at,
        done,
        final,
        final_sampled=final_sampled,
        training=training,
    )


def _read_json(path: Path) -> dict | None:
    """A file the study writes whole; None where it is absent or unreadable (only a hand edit does that)."""
    try:
        return json.loads(path.read_text()) if path.is_file() else None
    except ValueError:
        return None


def load_study(root: Path) -> list[Pair]:
    pairs = [p for d in sorted(Path(root).iterdir()) if d.is_dir() and (p := load_pair(d)) is not None]
    return [p for p in pairs if p.evals]


def _stats(values: Sequence[float]) -> dict:
    v = np.asarray(values, float)
    return {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max()), "n": int(v.size)}


def summarize(pairs: Sequence[Pair]) -> dict:
    """Per method: seeds, frames (the smallest final frame count over its seeds) and, for each metric of
    METRICS, mean/min/max over seeds of the per-seed mean over its last five evaluations."""
    out: dict[str, dict] = {}
    for algo in sorted({p.algo for p in pairs}, key=_order):
        mine = sorted((p for p in pairs if p.algo == algo), key=lambda p: p.seed)
        entry: dict = {"seeds": [p.seed for p in mine], "finished": [p.done is not None for p in mine]}
        finals = [p.frames(p.evals[-1]["version"]) for p in mine]
        entry["frames"] = (
            min(f for f in finals if f is not None) if any(f is not None for f in finals) else None
        )
        entry["evaluations"] = [len(p.evals) for p in mine]
        for name, key in METRICS.items():
            per_seed = [
                float(np.mean([e[key] for e in p.last()])) for p in mine if all(key in e for e in p.last())
            ]
            if per_seed:
                entry[name] = _stats(per_seed)
        entry["final_version_ir"] = _stats([p.evals[-1]["ir"] for p in mine])
        if mine and all(p.final for p in mine):
            entry["final_test"] = final_test_summary(mine)
        if mine and all(p.final_sampled for p in mine):
            entry["final_test_sampled"] = final_test_summary(mine, sampled=True)
        recorded = [p for p in mine if p.training]
        if recorded:  # runs from before the learner kept episodes.jsonl have none
            entry["training"] = {
                "seeds": [p.seed for p in recorded],
                "episodes": [p.training["episodes"] for p in recorded],
                "collisions": [p.training["collisions"] for p in recorded],
                **{
                    key: _stats([p.training[key] for p in recorded])
                    for key in ("collision_rate", "ir", "collisions_per_100k_steps")
                },
            }
        out[algo] = entry
    return out


def final_test_summary(pairs: Sequence[Pair], sampled: bool = False) -> dict:
    """The final weights' tests of one method's seeds (final_eval.json, or final_eval_sampled.json), per seed
    and pooled over them."""
    from iarl.evaluation import EvalReport, distinct_normal_tests, pooled_summary

    finals = [p.final_sampled if sampled else p.final for p in pairs]
    deterministic = any(f.get("policy_mode") == "mean" for f in finals)
    reports = []
    for f in finals:  # each seed's own evaluations: a mean-flying policy's Normal Test counts once per seed
        mine = [EvalReport(**r) for r in f["reports"]]
        reports += distinct_normal_tests(mine) if deterministic else mine
    pooled = pooled_summary(reports)
    return {
        "per_seed": {str(p.seed): f["summary"] for p, f in zip(pairs, finals, strict=True)},
        "episodes_per_scene": [len(f["eval_seeds"]) for f in finals],
        "policy_mode": "mean" if deterministic else "sample",
        # one binomial sample over every seed's episodes: the interval is the episodes' noise on these
        # scenes; the spread between seeds is in per_seed and in the last-five rows
        "pooled": pooled,
    }


def _order(algo: str) -> tuple[int, str]:
    return (PAPER_ORDER.index(algo) if algo in PAPER_ORDER else len(PAPER_ORDER), algo)


def _fmt(s: dict | None, pct: bool = False, digits: int = 1) -> str:
    if not s:
        return "-"
    f = (lambda x: f"{100 * x:.{digits}f}%") if pct else (lambda x: f"{x:.{digits}f}")
    return f"{f(s['mean'])} [{f(s['min'])}, {f(s['max'])}]" if s["n"] > 1 else f(s["mean"])


def table_markdown(summary: dict) -> str:
    """The paper's Table 1 layout (methods as columns) with ours under the paper's, then the other figures."""
    algos = [a for a in PAPER_ORDER if a in summary] + [a for a in summary if a not in PAPER_ORDER]
    head = "| | " + " | ".join(PAPER_LABELS.get(a, a) for a in algos) + " |"
    sep = "|---" * (len(algos) + 1) + "|"
    rows = [
        "| Average collision (NT), paper | "
        + " | ".join(f"{100 * PAPER_NT_COLLISION[a]:g}%" if a in PAPER_NT_COLLISION else "-" for a in algos)
        + " |",
        "| Average collision (NT), ours | "
        + " | ".join(_fmt(summary[a].get("nt_collision_last5"), pct=True, digits=0) for a in algos)
        + " |",
        "| Collision (IAT), ours | "
        + " | ".join(_fmt(summary[a].get("iat_collision_last5"), pct=True, digits=0) for a in algos)
        + " |",
        "| IR, ours | " + " | ".join(_fmt(summary[a].get("ir_last5"), pct=True) for a in algos) + " |",
        "| R_NT, ours | " + " | ".join(_fmt(summary[a].get("r_nt_last5"), digits=0) for a in algos) + " |",
        "| R_IAT, ours | " + " | ".join(_fmt(summary[a].get("r_iat_last5"), digits=0) for a in algos) + " |",
        "| Collision (NT), final weights, 95% interval | "
        + " | ".join(_fmt_final(summary[a].get("final_test"), "nt_collision") for a in algos)
        + " |",
        "| IR, final weights, 95% interval | "
        + " | ".join(_fmt_final(summary[a].get("final_test"), "ir") for a in algos)
        + " |",
        *(
            [
                "| Collision (NT), final weights sampling pi_theta | "
                + " | ".join(_fmt_final(summary[a].get("final_test_sampled"), "nt_collision") for a in algos)
                + " |",
                "| IR, final weights sampling pi_theta | "
                + " | ".join(_fmt_final(summary[a].get("final_test_sampled"), "ir") for a in algos)
                + " |",
            ]
            if any("final_test_sampled" in summary[a] for a in algos)
            else []
        ),
        "| Episodes crashed while training | "
        + " | ".join(_fmt_training(summary[a].get("training")) for a in algos)
        + " |",
        "| IR while training | "
        + " | ".join(
            "pi_ref flies every step"
            if expert_flies_training(a)
            else _fmt_training(summary[a].get("training"), "ir")
            for a in algos
        )
        + " |",
        "| Seeds | " + " | ".join(",".join(map(str, summary[a]["seeds"])) for a in algos) + " |",
        "| Frames trained | "
        + " | ".join(f"{summary[a]['frames']:,}" if summary[a]["frames"] else "-" for a in algos)
        + " |",
    ]
    return "\n".join([head, sep, *rows])


def _fmt_training(training: dict | None, key: str = "collision_rate") -> str:
    """A figure of the training record with the seeds it covers (the summary's `training.seeds`): for
    collisions the count and share for one seed, the share's mean [min, max] over several; for `ir` the rate."""
    if not training:
        return "-"
    n = len(training["seeds"])
    if key != "collision_rate":
        text = _fmt(training[key], pct=True)
    elif n == 1:
        text = f"{training['collisions'][0]:,} of {training['episodes'][0]:,} ({100 * training['collision_rate']['mean']:.1f}%)"
    else:
        text = _fmt(training["collision_rate"], pct=True)
    return f"{text} (seed{'s' if n > 1 else ''} {','.join(map(str, training['seeds']))})"


def _fmt_final(final: dict | None, key: str) -> str:
    """A final-test figure with its 95% interval and how many episodes per test it rests on."""
    if not final:
        return "-"
    pooled = final["pooled"]
    f = pooled[key]
    nt = key == "nt_collision"
    value, digits = (f["rate"], 0) if nt else (f["mean"], 1)
    n = pooled["episodes_per_test"] if nt else pooled.get("episodes_iat", pooled["episodes_per_test"])
    interval = f" [{100 * f['lo']:.{digits}f}, {100 * f['hi']:.{digits}f}]" if f.get("lo") is not None else ""
    return f"{100 * value:.{digits}f}%{interval} ({n} ep.)"


# --- figures -------------------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


# Figure 3's panels: the eval line's key and its title; the last two are the table's own metric (Normal-Test
# collisions) and the share of Normal Tests that reached the goal
CURVE_PANELS = (
    ("r_nt", "R_NT (Normal Test)"),
    ("r_iat", "R_IAT (Intervention Aided Test)"),
    ("ir", "IR (log scale below 1%: symlog)"),
    ("collision_rate_nt", "Normal-Test collisions"),
    ("success_rate_nt", "Normal-Test success"),
)
IR_LINE = 0.01  # the paper's IARL figure: IR below 1%


def figure_curves(pairs: Sequence[Pair], out: Path, references: dict | None = None) -> Path:
    """Figure 3 (`curves_figure`) written to `out/figure3_curves.png`."""
    plt = _plt()
    fig = curves_figure(pairs, references)
    path = out / "figure3_curves.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def curves_figure(pairs: Sequence[Pair], references: dict | None = None):
    """Figure 3: R_NT, R_IAT, IR, Normal-Test collisions and success against frames trained; a line per method
    (mean over seeds, on the versions every seed evaluated at the same frame count or the union interpolated)
    and a min-max band. The IR axis is linear below 0.1% and logarithmic above, so values under the 1% line
    stay apart."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(CURVE_PANELS), figsize=(5 * len(CURVE_PANELS), 4.2))
    for algo in sorted({p.algo for p in pairs}, key=_order):
        mine = [p for p in pairs if p.algo == algo]
        curves = []
        for p in mine:
            xs = [p.frames(e["version"]) for e in p.evals]
            keep = [i for i, x in enumerate(xs) if x is not None]
            if len(keep) >= 1:
                curves.append((np.array([xs[i] for i in keep], float), [p.evals[i] for i in keep]))
        if not curves:
            continue
        grid = np.unique(np.concatenate([c[0] for c in curves]))
        grid = grid[grid <= min(c[0].max() for c in curves)]  # frames every seed reached
        for ax, (key, _title) in zip(axes, CURVE_PANELS, strict=True):
            ys = np.array([np.interp(grid, x, [e.get(key, np.nan) for e in rows]) for x, rows in curves])
            (line,) = ax.plot(grid, ys.mean(0), label=PAPER_LABELS.get(algo, algo))
            if len(curves) > 1:
                ax.fill_between(grid, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.2, linewidth=0)
    for ax, (_key, title) in zip(axes, CURVE_PANELS, strict=True):
        ax.set_title(title)
        ax.set_xlabel("frames trained")
        ax.grid(alpha=0.3)
    if references:  # the two reference levels of IR: where a policy starts, and the expert's own line
        if "untrained_ir" in references:
            axes[2].axhline(
                references["untrained_ir"]["ir"]["mean"],
                color="0.4",
                ls="--",
                lw=1,
                label="untrained (5 seeds)",
            )
        if "expert_ir" in references:
            axes[2].axhline(
                references["expert_ir"]["ir"], color="0.4", ls=":", lw=1, label="pi_ref through G"
            )
    axes[2].axhline(IR_LINE, color="tab:red", ls="-", lw=0.8, alpha=0.6, label="1% (the paper's IARL)")
    axes[2].set_yscale("symlog", linthresh=1e-3)
    axes[2].set_ylim(bottom=0)
    axes[2].legend(fontsize=8)
    for i in (2, 3, 4):
        axes[i].yaxis.set_major_formatter(lambda v, _pos: f"{100 * v:.1f}%" if v < 0.1 else f"{100 * v:.0f}%")
    for i in (3, 4):
        axes[i].set_ylim(-0.02, 1.02)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return fig


TRAINING_BIN = 20_000  # frames per bin of the training IR panel


def training_ir_bins(rows: Sequence[dict], width: int = TRAINING_BIN) -> tuple[list[float], list[float]]:
    """The expert's share of the steps flown per `width` frames collected, from episode rows with `frames`,
    `steps` and `interventions`: (bin centres, shares). A last bin spanning less than half a width (the few
    episodes that end past the budget) joins the bin before it, so its handful of episodes does not draw a
    point of its own."""
    if not rows:
        return [], []
    frames = np.array([r["frames"] for r in rows], float)
    bins = (frames // width).astype(int)
    last = int(bins.max())
    if last > int(bins.min()) and frames.max() - last * width < width / 2:
        bins[bins == last] = int(bins[bins < last].max())
    steps = np.array([r["steps"] for r in rows], float)
    interventions = np.array([r["interventions"] for r in rows], float)
    xs, ys = [], []
    for b in np.unique(bins):
        mine = bins == b
        end = max(float((b + 1) * width), float(frames[mine].max()))
        xs.append((b * width + end) / 2)
        ys.append(float(interventions[mine].sum() / max(1.0, steps[mine].sum())))
    return xs, ys


def figure_training_safety(pairs: Sequence[Pair], out: Path) -> Path | None:
    """The paper's safety claim during training, from each pair's `episodes.jsonl`: crashed training episodes
    (cumulative) and the expert's share of the steps flown (per 20,000 frames) against frames collected, a line
    per pair (none on the right for a method whose expert flies every training step, SL: its share is 1 by
    construction, nor for one with no expert, RL: its 0% is by construction too). None when no pair has the
    record."""
    recorded = [(p, read_jsonl(p.path / "episodes.jsonl")) for p in pairs if p.training]
    if not recorded:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    colours: dict[str, str] = {}
    for p, rows in sorted(recorded, key=lambda pr: (_order(pr[0].algo), pr[0].seed)):
        rows = [r for r in rows if isinstance(r.get("frames"), int) and isinstance(r.get("steps"), int)]
        frames = np.array([r["frames"] for r in rows], float)
        label = f"{PAPER_LABELS.get(p.algo, p.algo)} s{p.seed}"
        colour = colours.get(p.algo)
        (line,) = axes[0].step(
            frames,
            np.cumsum([bool(r.get("collision")) for r in rows]),
            where="post",
            color=colour,
            label=label,
        )
        colours.setdefault(p.algo, line.get_color())
        # none for SL, whose expert flies every step (its share is 1 by construction), nor for a method with no
        # expert in the loop (RL), whose 0% is no measurement
        if not expert_flies_training(p.algo) and algorithms.spec(p.algo).needs_expert:
            xs, ys = training_ir_bins(rows)
            axes[1].plot(xs, ys, marker=".", color=colours[p.algo], label=label)
    axes[0].set_title("Training episodes crashed (cumulative)")
    axes[1].set_title(f"IR while training (per {TRAINING_BIN:,} frames)")
    axes[1].yaxis.set_major_formatter(lambda v, _pos: f"{100 * v:.1f}%")
    axes[1].set_ylim(bottom=0)
    for ax in axes:
        ax.set_xlabel("frames collected")
        ax.xaxis.set_major_formatter(lambda v, _pos: f"{v / 1000:g}k")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "figure5_training_safety.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def how_tested(pairs: Sequence[Pair]) -> str:
    """How the table's columns were flown, from the pairs' config.json: the policy mode of each method's tests,
    the world (--sim), and on which split the study's choices were made. A table whose columns were flown in
    different modes says so, since it then compares unlike with unlike."""
    modes: dict[str, set[str]] = {}
    worlds: set[tuple[str, ...]] = set()
    trained_on: set[str] = set()
    for p in pairs:
        flags = pair_flags(p)
        modes.setdefault(PAPER_LABELS.get(p.algo, p.algo), set()).add(
            policy_mode(flags.get("eval_policy", "auto"), p.algo)
        )
        worlds.add(tuple(flags.get("sim") or ()))
        scen_cfg = _read_json(p.path / "config.json") or {}
        n_val = scen_cfg.get("config", {}).get("scenarios", {}).get("n_validation")
        trained_on.add(
            "scenes 0..79 (80..89 held out for validation)" if n_val else "scenes 0..89 (no validation split)"
        )
    every = {m for ms in modes.values() for m in ms}
    mode_text = (
        "every column's tests " + ("fly pi_theta's mean" if every == {"mean"} else "sample pi_theta")
        if len(every) == 1
        else "the columns' tests are flown in different modes ("
        + ", ".join(f"{a}: {'/'.join(sorted(m))}" for a, m in modes.items())
        + "), so the table does not compare like with like"
    )
    world = ", ".join("--sim " + " ".join(w) if w else "the paper's world" for w in sorted(worlds))
    return (
        f"How it was tested: {mode_text}; world: {world}; actors trained on {', '.join(sorted(trained_on))}. "
        "Choices (the preset, a deviation, G's design, the checkpoint: the final weights) were made on training "
        "statistics or validation scenes where the study has a validation split; the test scenes are flown for "
        "this report."
    )


def pair_flags(pair: Pair) -> dict:
    """The `iarl up` flags a pair was trained with (its config.json), {} when unreadable."""
    try:
        return dict(json.loads((pair.path / "config.json").read_text())["args"])
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def figure_trajectories(flights_by_algo: dict[str, list[Flight]], out: Path) -> Path:
    """Figure 4: one panel per scene, each method's path; the steps the expert flew drawn in red."""
    plt = _plt()
    scenes = sorted({f.scene for fl in flights_by_algo.values() for f in fl})
    fig, axes = plt.subplots(1, len(scenes), figsize=(5 * len(scenes), 5.6), squeeze=False)
    colors = {"ppo": "tab:blue", "iarl": "tab:green", "dagger": "tab:orange"}
    for ax, scene in zip(axes[0], scenes, strict=True):
        draw_scene(ax, scene)
        for algo, flights in flights_by_algo.items():
            for f in (f for f in flights if f.scene == scene):
                color = colors.get(algo, "tab:purple")
                ax.plot(f.xy[:, 0], f.xy[:, 1], color=color, lw=1.6, label=PAPER_LABELS.get(algo, algo))
                g = np.flatnonzero(f.g)
                if g.size:
                    ax.scatter(f.xy[g, 0], f.xy[g, 1], s=6, color="red", zorder=3)
                if f.collision:
                    ax.plot(*f.xy[-1], marker="x", color=color, markersize=10, mew=2.5)
        ax.scatter([], [], s=6, color="red", label="expert flying (g = 1)")
        ax.set_xlim(-0.2, 10.2)
        ax.set_ylim(-1.5, 11.5)
        ax.set_aspect("equal")
        ax.set_title(f"test scene {scene}")
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path = out / "figure4_trajectories.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- the two reference figures ---------------------------------------------------------------------------------


def reference_flight(pairs: Sequence[Pair]) -> dict:
    """How the study's references are flown: in the world (`--sim`) and the mode (`--eval-policy`) of its IARL
    pair (the first pair when it has none), so "below the untrained policy's IR" compares like with like."""
    pair = next((p for p in pairs if p.algo == "iarl"), pairs[0] if pairs else None)
    flags = pair_flags(pair) if pair is not None else {}
    return {
        "policy_mode": policy_mode(flags.get("eval_policy", "auto"), "iarl"),
        "sim": list(flags.get("sim") or []),
    }


# references cached before they recorded how they were flown were flown this way
LEGACY_FLIGHT = {"policy_mode": "sample", "sim": []}


def flown_words(reference: dict) -> str:
    """'sampled' / 'flying its mean', and the world when it is not the default, of a cached reference."""
    flown = reference.get("flown", LEGACY_FLIGHT)
    mode = "flying its mean" if flown["policy_mode"] == "mean" else "sampled"
    return mode + (f", --sim {' '.join(flown['sim'])}" if flown["sim"] else "")


def untrained_ir(
    learner_seed: int,
    gate_path: str,
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    policy_mode: str = "sample",
    sim: list[str] | None = None,
) -> dict:
    """IR of the untrained policy (version 0 of a learner with `learner_seed`) over five evaluation seeds,
    flown as `policy_mode` says ("sample" or "mean") in the world of the `--sim` flags `sim`."""
    from iarl.algos import make_algorithm
    from iarl.config import AlgoConfig, ModelConfig

    weights = make_algorithm("iarl", ModelConfig(), AlgoConfig(), seed=learner_seed).export_weights()
    out = _eval_seeds(weights, gate_path, seeds, deterministic=policy_mode == "mean", sim=sim_config(sim))
    return out | {"flown": {"policy_mode": policy_mode, "sim": list(sim or [])}}


def _eval_seeds(
    weights: dict,
    gate_path: str,
    seeds: Sequence[int],
    deterministic: bool = False,
    sim: SimConfig | None = None,
) -> dict:
    from iarl.config import ModelConfig
    from iarl.evaluation import evaluate_seeds
    from iarl.policy.model import PolicyRunner

    runner = PolicyRunner(ModelConfig(), "chunk", weights=weights)
    reports = evaluate_seeds(runner, 0, seeds, gate_path, deterministic=deterministic, sim=sim) or []
    irs = [rep.ir for rep in reports]
    cols = [rep.collision_rate_nt for rep in reports]
    return {"ir": _stats(irs), "nt_collision": _stats(cols), "seeds": list(seeds)}


def expert_ir(gate_path: str, seed: int = 0, sim: list[str] | None = None) -> dict:
    """pi_ref flown through G on the 10 test scenes (in the world of the `--sim` flags `sim`): how often G
    takes over from the expert's own line, over the scenes (`ir`) and per scene (`per_scene`: steps flown, the
    steps G took, whether it arrived)."""
    from iarl.expert.expert import Expert
    from iarl.expert.gate import GateModel
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv

    test = scen.split(scen.generate())[1]
    expert = Expert(gate=GateModel(gate_path), mode="gated", seed=seed)
    cfg = sim_config(sim)
    per_scene = []
    for scene in test:
        env = NavigationEnv(cfg=cfg, scenes=[scene], render=False)
        env.reset(seed=seed, options={"scene": scene})
        expert.reset(scene.index)
        g_steps: list[int] = []
        steps = 0
        while True:
            d = expert.act(env.privileged())
            _obs, _r, terminated, truncated, info = env.step(np.clip(d.a_ref, -1.0, 1.0))
            if d.g:
                g_steps.append(steps)
            steps += 1
            if terminated or truncated:
                break
        env.close()
        per_scene.append(
            {"scene": scene.index, "steps": steps, "g_steps": g_steps, "success": bool(info.get("success"))}
        )
    rates = [len(row["g_steps"]) / row["steps"] for row in per_scene]
    return {
        "ir": float(np.mean(rates)),
        "scenes": len(test),
        "per_scene": per_scene,
        "flown": {"sim": list(sim or [])},
    }


def load_weights_npz(path: Path) -> dict[str, np.ndarray]:
    """A pair's `final_weights.npz` (float16 on disk) as float32 tensors for `PolicyRunner.load_weights`."""
    with np.load(path, allow_pickle=False) as z:  # plain arrays only: nothing is unpickled
        return {k: z[k].astype(np.float32) for k in z.files}


def load_final_weights(pair: Pair) -> dict | None:
    path = pair.path / "final_weights.npz"
    return load_weights_npz(path) if path.is_file() else None


# --- the whole report ------------------------------------------------------------------------------------------

FIG4_ALGOS = ("ppo", "iarl", "dagger")  # the paper's Figure 4
FIG4_SCENES = (90, 93, 96)  # three of the ten test scenes, fixed before any run was looked at


def write_report(
    root: Path, out: Path, gate_path: str | None = None, trajectories: bool = True, log=print
) -> dict:
    """Write report.md, summary.json and the figures of the study in `root` to `out`; returns the summary.

    The reference figures (untrained IR on five seeds, pi_ref's IR through G) are flown once and cached in
    `root/references.json`; `root/notes.md`, written by a person who looked at the figures, is included."""
    root, out = Path(root), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pairs = load_study(root)
    if not pairs:
        raise FileNotFoundError(
            f"no <algo>-s<seed> folder with eval.jsonl under {root}: run `iarl study` first"
        )
    # the table compares finished pairs only (equal frame budgets); a pair under way is drawn in Figure 3 and
    # listed under the runs, so the report shows its progress without putting its partial figures in the table
    finished = [p for p in pairs if p.done is not None]
    summary = {"methods": summarize(finished), "last_evaluations": LAST}
    summary["in_progress"] = [f"{p.algo}-s{p.seed}" for p in pairs if p.done is None]
    refs_path = root / "references.json"
    refs = json.loads(refs_path.read_text()) if refs_path.is_file() else {}
    if gate_path is None:
        from iarl.expert.gate_fit import ensure_default_gate

        gate_path = str(ensure_default_gate(log=log))
    flight = reference_flight(pairs)
    if refs.get("untrained_ir", {}).get("flown", LEGACY_FLIGHT) != flight:
        log(
            f"flying the untrained policy ({flight['policy_mode']}, sim {flight['sim'] or 'default'}) on five "
            "seeds (once; cached in references.json)"
        )
        refs["untrained_ir"] = untrained_ir(
            0, gate_path, policy_mode=flight["policy_mode"], sim=flight["sim"]
        )
    if refs.get("expert_ir", {}).get("flown", {"sim": LEGACY_FLIGHT["sim"]}) != {"sim": flight["sim"]}:
        log("flying pi_ref through G on the test scenes (once)")
        refs["expert_ir"] = expert_ir(gate_path, sim=flight["sim"])
    refs_path.write_text(json.dumps(refs, indent=2))
    summary["untrained_ir"] = refs["untrained_ir"]
    summary["expert_ir"] = refs["expert_ir"]
    figures = [figure_curves(pairs, out, refs)]
    if (safety := figure_training_safety(pairs, out)) is not None:
        figures.append(safety)
    if trajectories:
        flights = {}
        for algo in FIG4_ALGOS:
            pair = next((p for p in sorted(finished, key=lambda p: p.seed) if p.algo == algo), None)
            weights = load_final_weights(pair) if pair else None
            if weights is not None:
                flags = pair_flags(pair)  # flown as its tests fly it (DAgger its mean), in its own world
                mode = policy_mode(flags.get("eval_policy", "auto"), algo)
                log(
                    f"flying {algo}-s{pair.seed}'s final weights ({mode}) on test scenes {FIG4_SCENES} for Figure 4"
                )
                flights[algo] = fly_trajectories(
                    weights, FIG4_SCENES, gate_path, policy_mode=mode, sim=sim_config(flags.get("sim"))
                )
        if flights:
            figures.append(figure_trajectories(flights, out))
            summary["figure4"] = {
                a: [{"scene": f.scene, "steps": int(f.g.size), "ir": float(f.g.mean()) if f.g.size else 0.0,
                     "collision": f.collision, "success": f.success} for f in fl]
                for a, fl in flights.items()
            }  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    notes_path = root / "notes.md"
    notes = (
        notes_path.read_text()
        if notes_path.is_file()
        else "_No notes yet: look at the figures, then write notes.md._"
    )
    u, e = summary["untrained_ir"]["ir"], summary["expert_ir"]["ir"]
    lines = [
        f"# Study `{root.name}`: the paper's comparison",
        "",
        f"Generated by `iarl report {root}` from the pairs' `eval.jsonl` files. Each figure is the mean over the "
        f"last {LAST} evaluations of a run (each evaluation flies the 10 test scenes), then mean [min, max] over "
        "seeds. The rows marked *final weights* come from each pair's `final_eval.json` (`iarl study` flies the "
        "final weights in both tests on every test scene once per evaluation seed 0..K-1): the rate pooled over "
        "all those episodes and the method's seeds, with a 95% interval (Wilson for collisions; for IR the "
        "stratified standard error, the noise of the episodes on these scenes), and how many episodes per test. "
        "The rows *while training* come from each pair's `episodes.jsonl`, the learner's record of every training "
        "episode the actors flew, kept or dropped (IARL drops its collided episodes from training, not from this "
        "record); runs from before that record existed have none, so the row names the seeds it covers.",
        "",
        table_markdown(summary["methods"]),
        "",
        how_tested(pairs),
        "",
        f"Untrained policy (version 0, evaluation seeds 0-4, {flown_words(summary['untrained_ir'])}): IR "
        f"{100 * u['mean']:.1f}% [{100 * u['min']:.1f}%, {100 * u['max']:.1f}%]. pi_ref flown through G: IR "
        f"{100 * e:.2f}%.",
        "",
        "Runs: "
        + ", ".join(
            f"{p.algo}-s{p.seed} ({len(p.evals)} evaluations, "
            f"{'finished' if p.done is not None else 'under way: in Figure 3, not in the table'})"
            for p in sorted(pairs, key=lambda p: (_order(p.algo), p.seed))
        ),
        "",
        *[f"![{f.stem}]({f.name})" for f in figures],
        "",
        "## What the figures show",
        "",
        notes,
        "",
    ]
    (out / "report.md").write_text("\n".join(lines))
    return summary
