"""`isr-teleop report`: how ISR compares with other ways of thinning a dataset, measured on it.

For every episode the end-effector path is resampled by five methods — ISR with the published
(reference) gripper rule, ISR with gripper frames as constraints of the optimisation, uniform
N× downsampling, equal-chord sampling and Douglas–Peucker waypoints — and each kept subset is
measured with :func:`isr.summarize`. Across episodes, and across operators where something names
them, the report compares the distributions of the per-step displacement (the distance the arm
moves from one kept frame to the next): the paper's claim is that ISR makes them alike whoever
demonstrated, while uniform downsampling keeps each operator's pace.

The output directory holds ``report.md`` (self-contained apart from its PNGs), the PNGs and
``report.json`` with every number. Only the non-video columns are read; nothing is decoded.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.datasets.layout import committed_episodes
from app.datasets.reader import read_episode
from app.standardize.errors import MissingFeatureError
from app.standardize.resample import SourceDatasetError, read_source_info
from app.standardize.signals import episode_times
from app.standardize.sources import OfflineSelector

RAW_KEY = "all_frames"
METHOD_COLORS = {
    RAW_KEY: "#9e9e9e",
    "isr_reference": "#1f77b4",
    "isr_constrained": "#2ca02c",
    "uniform": "#ff7f0e",
    "equal_chord": "#9467bd",
    "douglas_peucker": "#d62728",
}
AUTO_OPERATOR_COLUMNS = ("operator", "operator_id", "operator_name")
MAX_EXAMPLE_EPISODES = 3


def find_dataset(root: str | Path) -> Path:
    """`root` itself if it is a LeRobot dataset, else its `raw/` (the recorder's layout)."""
    root = Path(root)
    if (root / "meta" / "info.json").is_file():
        return root
    if (root / "raw" / "meta" / "info.json").is_file():
        return root / "raw"
    raise SourceDatasetError(f"{root} is not a LeRobot dataset (no meta/info.json) and holds no raw/ dataset")


def parse_operators(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise ValueError(f"--operators needs comma-separated names, got {text!r}")
    return names


@dataclass(frozen=True)
class Method:
    key: str
    label: str
    short: str  # for plot axes
    explanation: str
    select: Callable[[np.ndarray, np.ndarray, np.ndarray | None], np.ndarray]


def methods_for(selector: OfflineSelector, *, uniform_step: int = 3, chord_m: float = 0.005,
                dp_epsilon_m: float = 0.005) -> list[Method]:
    import isr

    params = selector.params

    def isr_with(keyframes):
        return lambda p, t, g: isr.resample(p, t, params=params, gripper=g, keyframes=keyframes).indices

    return [
        Method("isr_reference", "ISR, reference keyframes", "ISR\nreference",
               "ISR's optimisation on the path, then the frames around every gripper change added "
               "afterwards (the published rule)", isr_with("reference")),
        Method("isr_constrained", "ISR, constrained keyframes", "ISR\nconstrained",
               "ISR's optimisation forced through the gripper-change frames, so the spacing around "
               "them is optimised too", isr_with("constrained")),
        Method("uniform", f"uniform {uniform_step}x", f"uniform\n{uniform_step}x",
               f"every {uniform_step}rd frame, whatever the arm does (the usual preprocessing)"
               if uniform_step == 3 else f"every {uniform_step}th frame, whatever the arm does",
               lambda p, t, g: isr.uniform(p, uniform_step, t).indices),
        Method("equal_chord", f"equal-chord {chord_m * 1000:g} mm", f"equal-chord\n{chord_m * 1000:g} mm",
               f"the next frame at least {chord_m * 1000:g} mm (straight line) from the last kept one",
               lambda p, t, g: isr.equal_chord(p, chord_m, t).indices),
        Method("douglas_peucker", f"DP waypoints {dp_epsilon_m * 1000:g} mm", f"DP\n{dp_epsilon_m * 1000:g} mm",
               f"Douglas-Peucker waypoints: as few frames as keep every recorded point within "
               f"{dp_epsilon_m * 1000:g} mm of the straight lines between them (AWE-style)",
               lambda p, t, g: isr.douglas_peucker(p, dp_epsilon_m, t).indices),
    ]


@dataclass
class EpisodeResult:
    episode_index: int
    operator: str | None
    length: int
    positions: np.ndarray
    timestamps: np.ndarray
    indices: dict[str, np.ndarray]
    summaries: dict[str, dict]

    def steps(self, key: str) -> np.ndarray:
        """Per-step displacement (m) between consecutive kept frames of method `key`."""
        idx = np.arange(self.length) if key == RAW_KEY else self.indices[key]
        return np.linalg.norm(np.diff(self.positions[idx], axis=0), axis=1)


@dataclass
class ReportResult:
    out: Path
    markdown: Path
    json: Path
    figures: list[Path] = field(default_factory=list)
    episodes: int = 0
    numbers: dict = field(default_factory=dict)


# ── operators ───────────────────────────────────────────────────────────────────────────


def _operator_labeller(root: Path, info: dict, operator_field: str | None, operators: tuple[str, ...] | None):
    """A function episode -> operator name (or None), and a sentence on where names come from."""
    if operators:
        names = ", ".join(operators)
        return (lambda ep: operators[ep.episode_index % len(operators)],
                f"assigned cyclically by episode index (--operators {names}: episode k is operator k mod "
                f"{len(operators)})")
    if operator_field == "task":
        return (lambda ep: ep.task, "the episode's task string (--operator-field task)")
    if operator_field is not None:
        if operator_field not in info["features"]:
            raise MissingFeatureError(f"--operator-field {operator_field!r} is not a feature of {root}")
        return (lambda ep: _first_value(ep.columns[operator_field]), f"feature {operator_field!r} (first frame)")
    for name in AUTO_OPERATOR_COLUMNS:
        if name in info["features"]:
            return (lambda ep, n=name: _first_value(ep.columns[n]), f"feature {name!r} (first frame)")
    tasks = {t for row in committed_episodes(root) for t in row["tasks"]}
    if len(tasks) > 1:
        return (lambda ep: ep.task, "the episodes' task strings (several tasks, no operator field)")
    return (lambda ep: None, None)


def _first_value(column: np.ndarray) -> str:
    value = np.asarray(column).reshape(len(column), -1)[0]
    return str(value[0] if value.size == 1 else value.tolist())


# ── statistics ──────────────────────────────────────────────────────────────────────────


def ks_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Kolmogorov–Smirnov statistic: the largest gap between the two empirical CDFs (0 = same)."""
    a, b = np.sort(np.asarray(a, float)), np.sort(np.asarray(b, float))
    if a.size == 0 or b.size == 0:
        return math.nan
    grid = np.concatenate([a, b])
    return float(np.max(np.abs(np.searchsorted(a, grid, side="right") / a.size
                               - np.searchsorted(b, grid, side="right") / b.size)))


def _cv(values) -> float:
    values = np.asarray([v for v in values if np.isfinite(v)], float)
    if values.size < 2 or values.mean() == 0:
        return math.nan
    return float(values.std() / values.mean())


def _mean(values) -> float:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(values)) if values else math.nan


def spread_figures(episodes: list[EpisodeResult], keys: list[str]) -> dict:
    """Per method: how alike the per-step displacement distributions are across episodes and operators."""
    out = {}
    by_operator: dict[str, list[EpisodeResult]] = {}
    for ep in episodes:
        if ep.operator is not None:
            by_operator.setdefault(ep.operator, []).append(ep)
    for key in keys:
        per_episode_median = [float(np.median(s)) if (s := ep.steps(key)).size else math.nan for ep in episodes]
        entry = {"episode_median_step_m": per_episode_median, "episode_spread_cv": _cv(per_episode_median)}
        if len(by_operator) >= 2:
            pooled = {op: np.concatenate([ep.steps(key) for ep in eps]) for op, eps in by_operator.items()}
            medians = {op: float(np.median(s)) for op, s in pooled.items()}
            names = sorted(pooled)
            pairs = [ks_distance(pooled[a], pooled[b]) for i, a in enumerate(names) for b in names[i + 1:]]
            entry.update(operator_median_step_m=medians, operator_spread_cv=_cv(list(medians.values())),
                         operator_max_ks=float(np.nanmax(pairs)))
        out[key] = entry
    return out


# ── the report ──────────────────────────────────────────────────────────────────────────


def analyse_episode(root: Path, episode_index: int, selector: OfflineSelector, methods: list[Method],
                    label_operator) -> EpisodeResult:
    import isr

    episode = read_episode(root, episode_index)
    positions = selector.source.positions(episode)
    gripper = selector.source.gripper(episode)
    timestamps, _ = episode_times(episode.columns, episode.length, episode.fps,
                                  use_capture_times=selector.use_capture_times)
    indices, summaries = {}, {}
    for method in methods:
        idx = np.asarray(method.select(positions, timestamps, gripper), dtype=np.int64)
        indices[method.key] = idx
        summaries[method.key] = isr.summarize(positions, timestamps, idx, gripper, params=selector.params).as_dict()
    return EpisodeResult(episode_index, label_operator(episode), episode.length, positions, timestamps, indices,
                         summaries)


def build_report(
    root: str | Path,
    out: str | Path,
    selector: OfflineSelector,
    *,
    operator_field: str | None = None,
    operators: tuple[str, ...] | None = None,
    max_episodes: int | None = None,
    uniform_step: int = 3,
    chord_m: float = 0.005,
    dp_epsilon_m: float = 0.005,
) -> ReportResult:
    """Analyse the dataset at `root` (a LeRobot dataset or a recorder dataset dir) and write the report to `out`."""
    root = find_dataset(root)
    info = read_source_info(root)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = committed_episodes(root)
    if not rows:
        raise SourceDatasetError(f"{root} has no finished episode")
    count = len(rows) if max_episodes is None else min(len(rows), max_episodes)
    methods = methods_for(selector, uniform_step=uniform_step, chord_m=chord_m, dp_epsilon_m=dp_epsilon_m)
    label_operator, operator_source = _operator_labeller(root, info, operator_field, operators)
    episodes = [analyse_episode(root, k, selector, methods, label_operator) for k in range(count)]
    first = read_episode(root, 0)
    time_source = episode_times(first.columns, first.length, first.fps, use_capture_times=selector.use_capture_times)[1]

    keys = [m.key for m in methods]
    per_method = {}
    for m in methods:
        s = [ep.summaries[m.key] for ep in episodes]
        per_method[m.key] = {
            "label": m.label,
            "kept_ratio": _mean(x["kept_ratio"] for x in s),
            "spacing_cv": _mean(x["spacing_cv"] for x in s),
            "pause_fraction": _mean(x["pause_fraction"] for x in s),
            "gripper_event_retention": _mean(x["gripper_event_retention"] for x in s),
            "max_deviation_m": max(x["max_deviation_m"] for x in s),
            "mean_max_deviation_m": _mean(x["max_deviation_m"] for x in s),
            "mean_step_m": _mean(x["mean_step_m"] for x in s),
        }
    spread = spread_figures(episodes, [RAW_KEY, *keys])
    numbers = {
        "dataset": str(root.resolve()),
        "episodes": count,
        "fps": info["fps"],
        "positions": selector.source.describe_positions(),
        "gripper": selector.source.describe_gripper(),
        "timestamps": time_source,
        "isr_params": selector.settings()["params"],
        "operators": operator_source,
        "methods": per_method,
        "spread": spread,
        "per_episode": [
            {"episode_index": ep.episode_index, "operator": ep.operator, "frames": ep.length,
             "summaries": ep.summaries} for ep in episodes
        ],
    }

    figures = _plot_all(out, episodes, methods, per_method, spread, info["fps"])
    markdown = out / "report.md"
    markdown.write_text(_markdown(numbers, methods, episodes, figures, operator_source), encoding="utf-8")
    json_path = out / "report.json"
    json_path.write_text(json.dumps(_finite(numbers), indent=2) + "\n", encoding="utf-8")
    return ReportResult(out, markdown, json_path, list(figures.values()), count, numbers)


def _finite(value):
    """JSON has no NaN: missing figures become null."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# ── plots ───────────────────────────────────────────────────────────────────────────────


def _example_episodes(episodes: list[EpisodeResult]) -> list[EpisodeResult]:
    """The first episode of each operator (or the first episodes), at most MAX_EXAMPLE_EPISODES."""
    seen, chosen = set(), []
    for ep in episodes:
        if ep.operator not in seen:
            seen.add(ep.operator)
            chosen.append(ep)
    for ep in episodes:
        if len(chosen) >= MAX_EXAMPLE_EPISODES:
            break
        if ep not in chosen:
            chosen.append(ep)
    return chosen[:MAX_EXAMPLE_EPISODES]


def _title(ep: EpisodeResult) -> str:
    return f"episode {ep.episode_index}" + (f" ({ep.operator})" if ep.operator else "")


def _plot_all(out: Path, episodes, methods, per_method, spread, fps) -> dict[str, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 9, "axes.titlesize": 10, "figure.dpi": 100})
    figures: dict[str, Path] = {}
    for ep in _example_episodes(episodes):
        figures[f"path_{ep.episode_index}"] = _plot_paths(plt, out, ep, methods)
        figures[f"speed_{ep.episode_index}"] = _plot_speed(plt, out, ep, methods, fps)
    figures["summary"] = _plot_summary(plt, out, methods, per_method, spread)
    figures["steps"] = _plot_steps(plt, out, episodes, methods)
    return figures


def _plot_paths(plt, out: Path, ep: EpisodeResult, methods) -> Path:
    p = ep.positions * 1000.0
    fig = plt.figure(figsize=(3.2 * len(methods), 3.6))
    for i, m in enumerate(methods):
        ax = fig.add_subplot(1, len(methods), i + 1, projection="3d")
        idx = ep.indices[m.key]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color="#b0b0b0", linewidth=1.0, label="recorded path")
        ax.scatter(p[idx, 0], p[idx, 1], p[idx, 2], s=9, color=METHOD_COLORS[m.key], depthshade=False,
                   label="kept frames")
        ax.set_title(f"{m.label}\n{idx.size} of {ep.length} frames kept", pad=0)
        ax.set_xlabel("x (mm)", labelpad=-4)
        ax.set_ylabel("y (mm)", labelpad=-4)
        ax.set_zlabel("z (mm)", labelpad=-4)
        ax.tick_params(labelsize=6, pad=-2)
        ax.view_init(elev=25, azim=-60)
    fig.suptitle(f"End-effector path of {_title(ep)}: grey = every recorded frame, dots = frames each method keeps")
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    path = out / f"path_episode_{ep.episode_index}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def _plot_speed(plt, out: Path, ep: EpisodeResult, methods, fps) -> Path:
    fig, axes = plt.subplots(len(methods) + 1, 1, figsize=(10, 1.55 * (len(methods) + 1) + 0.6))
    dt = np.diff(ep.timestamps)
    raw_speed = np.linalg.norm(np.diff(ep.positions, axis=0), axis=1) / np.where(dt > 0, dt, np.nan)
    axes[0].plot(ep.timestamps[1:], raw_speed, color="#555555", linewidth=1.0)
    axes[0].set_title(f"recorded, over real time: {ep.length} frames, {ep.timestamps[-1]:.1f} s "
                      "(flat at zero = pauses)", loc="left")
    for ax, m in zip(axes[1:], methods, strict=True):
        steps = ep.steps(m.key) * fps
        x = np.arange(1, steps.size + 1) / fps
        ax.step(x, steps, where="pre", color=METHOD_COLORS[m.key], linewidth=1.2)
        ax.set_title(f"{m.label}, played back at {fps} fps: {steps.size + 1} frames, "
                     f"{(steps.size + 1) / fps:.1f} s", loc="left")
    for ax in axes:
        ax.set_ylabel("m/s")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].set_xlabel("time in the recording (s)")
    axes[-1].set_xlabel("time in the resampled episode = frame_index / fps (s)")
    fig.suptitle(f"End-effector speed of {_title(ep)}: recorded, and as each resampled copy plays it back "
                 "(even = steady pacing)")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    path = out / f"speed_episode_{ep.episode_index}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def _plot_summary(plt, out: Path, methods, per_method, spread) -> Path:
    panels = [
        ("kept_ratio", "kept ratio\n(share of frames kept)", 1.0, "{:.0%}"),
        ("spacing_cv", "spacing unevenness\n(CV of step length; lower = more even)", 1.0, "{:.2f}"),
        ("pause_fraction", "pause fraction\n(kept steps < 2 mm; lower = fewer pauses)", 1.0, "{:.0%}"),
        ("gripper_event_retention", "gripper events kept\n(higher = better)", 1.0, "{:.0%}"),
        ("max_deviation_m", "max deviation from the path\n(mm, worst episode; lower = better)", 1000.0, "{:.1f}"),
        ("spread", "", 1.0, "{:.2f}"),
    ]
    has_operators = any("operator_spread_cv" in spread[m.key] for m in methods)
    spread_key = "operator_spread_cv" if has_operators else "episode_spread_cv"
    spread_title = ("step-size spread across operators\n(CV of their median steps; lower = more alike)"
                    if has_operators else "step-size spread across episodes\n(CV of their median steps; lower = more alike)")
    fig, axes = plt.subplots(2, 3, figsize=(12, 7))
    labels = [m.short for m in methods]
    colors = [METHOD_COLORS[m.key] for m in methods]
    for ax, (key, title, scale, fmt) in zip(axes.ravel(), panels, strict=True):
        if key == "spread":
            values = [spread[m.key].get(spread_key, math.nan) for m in methods]
            title = spread_title
        else:
            values = [per_method[m.key][key] * scale for m in methods]
        shown = [0.0 if not np.isfinite(v) else v for v in values]
        bars = ax.bar(range(len(methods)), shown, color=colors)
        for bar, v in zip(bars, values, strict=True):
            ax.annotate("n/a" if not np.isfinite(v) else fmt.format(v), (bar.get_x() + bar.get_width() / 2,
                        bar.get_height()), ha="center", va="bottom", fontsize=8)
        ax.set_title(title, fontsize=9)
        ax.set_xticks(range(len(methods)), labels, fontsize=8)
        ax.margins(y=0.18)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Per-method summary (means over episodes; max deviation is the worst episode)")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    path = out / "summary.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def _plot_steps(plt, out: Path, episodes, methods) -> Path:
    groups = sorted({ep.operator for ep in episodes if ep.operator is not None})
    keys = [RAW_KEY, *[m.key for m in methods]]
    labels = {RAW_KEY: "all frames (raw)", **{m.key: m.label for m in methods}}
    fig, axes = plt.subplots(1, len(keys), figsize=(2.4 * len(keys), 4.4), sharey=True)
    for ax, key in zip(axes, keys, strict=True):
        if groups:
            data = [np.concatenate([ep.steps(key) for ep in episodes if ep.operator == g]) * 1000 for g in groups]
            names = groups
        else:
            data = [ep.steps(key) * 1000 for ep in episodes]
            names = [str(ep.episode_index) for ep in episodes]
        data = [np.maximum(d, 1e-3) for d in data]  # log axis: a zero step is drawn at 0.001 mm
        ax.boxplot(data, showfliers=False, patch_artist=True,
                   boxprops={"facecolor": METHOD_COLORS[key], "alpha": 0.6}, medianprops={"color": "black"})
        ax.set_xticks(range(1, len(names) + 1), names, rotation=45 if len(names) > 3 else 0, fontsize=7)
        ax.set_yscale("log")
        ax.set_title(labels[key].replace(", ", ",\n").replace(" waypoints", "\nwaypoints"), fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("step between kept frames (mm, log scale)")
    fig.suptitle("Per-step displacement by " + ("operator" if groups else "episode")
                 + ": boxes at the same height = the same pacing whoever demonstrated")
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    path = out / "steps_by_operator.png"
    fig.savefig(path)
    plt.close(fig)
    return path


# ── markdown ────────────────────────────────────────────────────────────────────────────


def _pct(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.1%}"


def _num(v, fmt="{:.2f}") -> str:
    return "n/a" if v is None or not np.isfinite(v) else fmt.format(v)


def _markdown(numbers: dict, methods: list[Method], episodes: list[EpisodeResult], figures: dict[str, Path],
              operator_source: str | None) -> str:
    pm, spread = numbers["methods"], numbers["spread"]
    params = numbers["isr_params"]
    lines = [
        "# ISR resampling report",
        "",
        f"Dataset `{numbers['dataset']}`: {numbers['episodes']} episode(s) at {numbers['fps']} fps, "
        f"{sum(ep.length for ep in episodes)} frames.",
        "",
        "Every episode's end-effector path is thinned by five methods, and each result is measured. "
        "Nothing is written to the dataset.",
        "",
        f"- Positions: {numbers['positions']}; gripper: {numbers['gripper'] or 'none'}; timestamps: "
        f"{numbers['timestamps']}.",
        f"- ISR parameters: d_target = {params['d_target']}, lambda_vel = {params['lambda_vel']}, "
        f"lambda_acc = {params['lambda_acc']}, gripper threshold = {params['gripper_threshold']}.",
        f"- Operators: {operator_source or 'not named (pass --operators or --operator-field to compare operators)'}.",
        "",
        "## The methods",
        "",
    ]
    lines += [f"- **{m.label}**: {m.explanation}." for m in methods]
    lines += [
        "",
        "ISR (Information-Standardized Trajectory Resampling) keeps the recorded frames for which every "
        "gap between consecutive kept frames carries about the same amount of motion \"information\" "
        "(distance moved plus acceleration inside the gap), so pauses shrink to a frame or two and fast "
        "or complex motion keeps more frames.",
        "",
        "## Per-method summary",
        "",
        "| method | kept ratio | spacing unevenness | pause fraction | gripper events kept | max deviation (mm) "
        "| mean step (mm) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for m in methods:
        r = pm[m.key]
        lines.append(f"| {m.label} | {_pct(r['kept_ratio'])} | {_num(r['spacing_cv'])} | "
                     f"{_pct(r['pause_fraction'])} | {_pct(r['gripper_event_retention'])} | "
                     f"{_num(r['max_deviation_m'] * 1000, '{:.1f}')} | {_num(r['mean_step_m'] * 1000, '{:.1f}')} |")
    lines += [
        "",
        "How to read it:",
        "",
        "- **kept ratio**: share of the recorded frames the method keeps (uniform 3x keeps 33 %).",
        "- **spacing unevenness**: standard deviation / mean of the distance between consecutive kept "
        "frames (0 = perfectly even spacing in space).",
        "- **pause fraction**: share of kept steps where the arm moved less than 2 mm, i.e. frames spent "
        "standing still.",
        "- **gripper events kept**: share of gripper open/close changes that have a kept frame within one "
        "frame of them (n/a when the gripper does not move or is not given).",
        "- **max deviation**: the farthest any recorded frame lies from the straight segments joining the "
        "kept frames, over all episodes: how much of the path's shape is lost.",
        "",
        f"![Per-method summary]({figures['summary'].name})",
        "",
        "## Is the pacing alike across episodes and operators?",
        "",
        "The displacement from one kept frame to the next is what a policy trained on the resampled data "
        "sees as one step. If it depends on who demonstrated, the policy has to learn several paces. "
        "Below, for each method: the median step per operator, their spread (standard deviation / mean "
        "of those medians; 0 = every operator has the same median step) and the largest "
        "Kolmogorov-Smirnov distance between two operators' step distributions (0 = identical, "
        "1 = no overlap). The spread across episodes is the same figure over per-episode medians.",
        "",
    ]
    operator_names = sorted({ep.operator for ep in episodes if ep.operator is not None})
    keys = [RAW_KEY, *[m.key for m in methods]]
    labels = {RAW_KEY: "all frames (no resampling)", **{m.key: m.label for m in methods}}
    if len(operator_names) >= 2:
        head = " | ".join(f"median step {op} (mm)" for op in operator_names)
        lines += [f"| method | {head} | spread across operators | max KS distance | spread across episodes |",
                  "|---|" + "---:|" * (len(operator_names) + 3)]
        for key in keys:
            s = spread[key]
            medians = " | ".join(_num(s["operator_median_step_m"][op] * 1000, "{:.1f}") for op in operator_names)
            lines.append(f"| {labels[key]} | {medians} | {_num(s['operator_spread_cv'])} | "
                         f"{_num(s['operator_max_ks'])} | {_num(s['episode_spread_cv'])} |")
        lowest_spread = min((m.key for m in methods), key=lambda k: spread[k]["operator_spread_cv"])
        lowest_ks = min((m.key for m in methods), key=lambda k: spread[k]["operator_max_ks"])
        fewest = min(sum(ep.operator == op for ep in episodes) for op in operator_names)
        lines += ["", f"Measured on this dataset: smallest spread of median steps across operators: "
                      f"{labels[lowest_spread]} ({_num(spread[lowest_spread]['operator_spread_cv'])}); most "
                      f"alike step distributions (smallest max KS distance): {labels[lowest_ks]} "
                      f"({_num(spread[lowest_ks]['operator_max_ks'])}). For comparison {labels['uniform']}: "
                      f"{_num(spread['uniform']['operator_spread_cv'])} and {_num(spread['uniform']['operator_max_ks'])}; "
                      f"every frame: {_num(spread[RAW_KEY]['operator_spread_cv'])} and "
                      f"{_num(spread[RAW_KEY]['operator_max_ks'])}."
                  + (f" With {fewest} episode(s) for some operator these figures are noisy." if fewest < 5 else "")]
    else:
        lines += ["| method | spread across episodes |", "|---|---:|"]
        lines += [f"| {labels[k]} | {_num(spread[k]['episode_spread_cv'])} |" for k in keys]
        lines += ["", "No operator names were found, so only episodes are compared. Name operators with "
                      "`--operators a,b,c` (cyclic by episode index) or `--operator-field FIELD`."]
    lines += ["", f"![Per-step displacement]({figures['steps'].name})", "", "## Example episodes", ""]
    for ep in _example_episodes(episodes):
        lines += [f"### {_title(ep).capitalize()}: {ep.length} frames", "",
                  "| method | kept | spacing unevenness | pause fraction | max deviation (mm) |",
                  "|---|---:|---:|---:|---:|"]
        for m in methods:
            s = ep.summaries[m.key]
            lines.append(f"| {m.label} | {s['n_kept']} | {_num(s['spacing_cv'])} | {_pct(s['pause_fraction'])} | "
                         f"{_num(s['max_deviation_m'] * 1000, '{:.1f}')} |")
        lines += ["", f"![Path of episode {ep.episode_index}]({figures[f'path_{ep.episode_index}'].name})", "",
                  f"![Speed of episode {ep.episode_index}]({figures[f'speed_{ep.episode_index}'].name})", ""]
    lines += ["## All episodes", "", "| episode | operator | frames | " + " | ".join(f"kept {m.label}" for m in methods)
              + " |", "|---:|---|---:|" + "---:|" * len(methods)]
    for ep in episodes:
        kept = " | ".join(f"{ep.summaries[m.key]['n_kept']} ({ep.summaries[m.key]['kept_ratio']:.0%})" for m in methods)
        lines.append(f"| {ep.episode_index} | {ep.operator or '-'} | {ep.length} | {kept} |")
    lines += ["", "Every number above is in `report.json`.", ""]
    return "\n".join(lines)


__all__ = ["ReportResult", "build_report", "find_dataset", "ks_distance", "methods_for", "parse_operators",
           "spread_figures"]
