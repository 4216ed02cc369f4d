"""The paper's comparisons with error bars, and a byte-budget curve: one command that trains every
variant for every seed on one schedule, scores them on the same validation frames, and writes the
tables (mean ± half the spread over seeds) and the plots.

    python -m mcop_edge.models.ablations --data data/tiny --out runs/ablations --like models/zoo/tiny \\
        --epochs 1 --seeds 0 1 --max-frames 25 --figures docs/figures

- **AAR vs conv vs avg vs none** (`--compress`), each trained with peers, DMPG at ξ = 0.8.
- **DMPG vs sending everything**: a `--select full`-trained model against the AAR model at
  ξ = 0.6, 0.7, 0.8, 0.9 (the same weights; ξ is an inference setting), mIoU against bytes.
- **UAV count**: the AAR model in swarms of 1, 2, 3 and 4 UAVs. Every UAV of each frame is scored,
  each in a swarm of itself and the UAVs after it (cyclically), inside the same `mask_swarm`
  (that of all four): every point scores the same egos in the same voxels, so more UAVs can
  only add information.
- **Byte budget**: the AAR model with every transmission trimmed to 256 B, 512 B, 1 KiB and 2 KiB
  (the best-quality cells that fit, the daemons' rule), against no budget and against alone.

The variants take every other training setting from `--like` (a model folder or run folder with
a train.json: the bundled model's levers), so the ablations are of the model that ships. A variant
whose run folder already holds model.pt is not trained again; one with only last.pt is resumed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

COMPRESS = ("aar", "conv", "avg", "none")
THRESHOLDS = (0.6, 0.7, 0.8, 0.9)
UAV_COUNTS = (1, 2, 3, 4)
BUDGETS = (256, 512, 1024, 2048)
# TrainConfig fields an ablation sets itself; everything else comes from --like
OWN_FIELDS = ("data", "out", "compress", "select", "threshold", "epochs", "seed", "max_steps", "resume", "collab")


@dataclass(frozen=True)
class AblationConfig:
    data: str
    out: str
    like: str | None = None  # folder with a train.json whose settings every variant shares
    epochs: int = 1
    seeds: tuple[int, ...] = (0, 1)
    max_frames: int | None = 25  # validation frames scored
    figures: str | None = None  # folder for the PNG plots
    variants: tuple[str, ...] = COMPRESS + ("full",)
    max_steps: int | None = None  # stop every run early (smoke runs); the schedule still spans `epochs`
    shared: dict = field(default_factory=dict)  # TrainConfig overrides read from `like`


def shared_settings(like: str | None) -> dict:
    """The TrainConfig fields of `like`'s train.json that the variants share (not OWN_FIELDS)."""
    if like is None:
        return {}
    path = Path(like) / "train.json" if Path(like).is_dir() else Path(like)
    if not path.is_file():
        raise ValueError(f"--like {like}: no train.json there")
    train = json.loads(path.read_text()).get("train", {})
    from .train import TrainConfig

    known = {f.name for f in dataclasses.fields(TrainConfig)}
    return {k: v for k, v in train.items() if k in known and k not in OWN_FIELDS}


def train_variant(cfg: AblationConfig, variant: str, seed: int) -> Path:
    from .train import TrainConfig, train

    run = Path(cfg.out) / f"{variant}-s{seed}"
    if (run / "model.pt").is_file():
        return run
    tc = TrainConfig(**{**cfg.shared, "data": cfg.data, "out": str(run), "collab": True, "seed": seed,
                        "epochs": cfg.epochs, "compress": "aar" if variant == "full" else variant,
                        "select": "full" if variant == "full" else "dmpg", "threshold": 0.8,
                        "max_steps": cfg.max_steps, "resume": (run / "last.pt").is_file()})
    train(tc, progress=False)
    return run


def settings_for(variant: str):
    from .evaluate import Setting

    base = [Setting("alone", collaborate=False), Setting("together")]
    if variant != "aar":
        return base
    return base + [Setting(f"xi{t}", threshold=t) for t in THRESHOLDS if t != 0.8] + \
        [Setting(f"uavs{n}", uavs=n, every_ego=True) for n in UAV_COUNTS if n not in (1, 4)] + \
        [Setting(f"budget{b}", budget=b) for b in BUDGETS]


def score_variant(cfg: AblationConfig, run: Path, variant: str) -> dict:
    from .checkpoint import load_model
    from .data.source import ModelInput, open_dataset
    from .evaluate import evaluate_settings

    cached = run / "ablation_eval.json"
    if cached.is_file():
        saved = json.loads(cached.read_text())
        if saved.get("max_frames") == cfg.max_frames and scored_as(saved["results"], settings_for(variant)):
            return saved["results"]
    model, _ = load_model(run / "model.pt")
    ds = open_dataset(cfg.data, split="val", fit=ModelInput.of(model.cfg))
    keys = ds.keys[: cfg.max_frames] if cfg.max_frames else ds.keys
    results = evaluate_settings(model, ds, keys, settings_for(variant), progress=False)
    cached.write_text(json.dumps({"max_frames": cfg.max_frames, "results": results}, indent=1) + "\n")
    return results


def scored_as(results: dict, settings: list) -> bool:
    """Whether cached results are those of exactly these settings (a field added since reads as its default)."""
    from .evaluate import Setting

    return sorted(results) == sorted(s.name for s in settings) and \
        all(Setting(**results[s.name]["setting"]) == s for s in settings)


def run_all(cfg: AblationConfig, log=print) -> dict:
    scores: dict[str, dict[int, dict]] = {}
    for seed in cfg.seeds:
        for variant in cfg.variants:
            done = (Path(cfg.out) / f"{variant}-s{seed}" / "model.pt").is_file()
            log(f"{variant} seed {seed}: " + ("trained before, in " + cfg.out if done else "training"))
            run = train_variant(cfg, variant, seed)
            log(f"{variant} seed {seed}: scoring")
            scores.setdefault(variant, {})[seed] = score_variant(cfg, run, variant)
    summary = summarise(scores)
    out = Path(cfg.out)
    (out / "ablations.json").write_text(json.dumps({"config": dataclasses.asdict(cfg), "scores": scores,
                                                    "summary": summary}, indent=1) + "\n")
    (out / "ablations.md").write_text(tables(summary, cfg) + "\n")
    if cfg.figures:
        plot(summary, Path(cfg.figures))
    return summary


def miou(result: dict, mask: str = "in_mask_swarm") -> float:
    return 100.0 * result[mask]["miou"]


def bytes_of(result: dict) -> float:
    return result["cv_bytes"]["mean"]


def gain_kept(r: dict, key: str) -> float:
    """Share of the unbudgeted gain over alone that setting `key` keeps."""
    return (miou(r[key]) - miou(r["alone"])) / max(miou(r["together"]) - miou(r["alone"]), 1e-9)


def mean_spread(values: list[float]) -> dict:
    """Mean and half the range over seeds (with 2 seeds: each seed is mean ± spread)."""
    v = np.asarray(values, np.float64)
    return {"mean": float(v.mean()), "spread": float((v.max() - v.min()) / 2), "values": [float(x) for x in v]}


def summarise(scores: dict) -> dict:
    """Per figure of the tables: mean ± spread over the seeds."""
    def over_seeds(variant: str, fn) -> dict:
        return mean_spread([fn(r) for r in scores[variant].values()])

    s: dict = {"compress": {}, "selection": {}, "uavs": {}, "budget": {}}
    for v in COMPRESS:
        if v in scores:
            s["compress"][v] = {"alone_camera": over_seeds(v, lambda r: miou(r["alone"], "in_mask_camera")),
                                "alone_swarm": over_seeds(v, lambda r: miou(r["alone"])),
                                "together": over_seeds(v, lambda r: miou(r["together"])),
                                "gain": over_seeds(v, lambda r: miou(r["together"]) - miou(r["alone"])),
                                "bytes": over_seeds(v, lambda r: bytes_of(r["together"]))}
    if "aar" in scores:
        for t in THRESHOLDS:
            key = "together" if t == 0.8 else f"xi{t}"
            s["selection"][f"dmpg xi={t}"] = {"together": over_seeds("aar", lambda r, key=key: miou(r[key])),
                                              "bytes": over_seeds("aar", lambda r, key=key: bytes_of(r[key]))}
        for n in UAV_COUNTS:
            key = {1: "alone", 4: "together"}.get(n, f"uavs{n}")
            s["uavs"][n] = over_seeds("aar", lambda r, key=key: miou(r[key]))
        s["budget"]["alone"] = {"together": over_seeds("aar", lambda r: miou(r["alone"])),
                                "bytes": {"mean": 0.0, "spread": 0.0}}
        for b in BUDGETS:
            key = f"budget{b}"
            s["budget"][b] = {"together": over_seeds("aar", lambda r, key=key: miou(r[key])),
                              "bytes": over_seeds("aar", lambda r, key=key: bytes_of(r[key])),
                              "gain_kept": over_seeds("aar", lambda r, key=key: gain_kept(r, key))}
        s["budget"]["none"] = {"together": s["compress"]["aar"]["together"], "bytes": s["compress"]["aar"]["bytes"]}
    if "full" in scores:
        s["selection"]["full (trained and run so)"] = {
            "together": over_seeds("full", lambda r: miou(r["together"])),
            "bytes": over_seeds("full", lambda r: bytes_of(r["together"]))}
    return s


def pm(x: dict, digits: int = 2) -> str:
    return f"{x['mean']:.{digits}f} ± {x['spread']:.{digits}f}"


def tables(s: dict, cfg: AblationConfig) -> str:
    seeds = ", ".join(str(x) for x in cfg.seeds)
    lines = [f"Seeds {seeds}; {cfg.epochs} epoch(s) each; the first {cfg.max_frames or 'all'} validation frames; "
             "mIoU in % (mean ± half the spread over seeds)."]
    if s["compress"]:
        lines += ["", "| compression | alone, mask_camera | alone, mask_swarm | with peers, mask_swarm | gain | "
                  "bytes per transmission |", "|---|---|---|---|---|---|"]
        for v, r in s["compress"].items():
            lines.append(f"| {v} | {pm(r['alone_camera'])} | {pm(r['alone_swarm'])} | {pm(r['together'])} | "
                         f"{pm(r['gain'])} | {pm(r['bytes'], 0)} |")
    if s["selection"]:
        lines += ["", "| selection | with peers, mask_swarm | bytes per transmission |", "|---|---|---|"]
        lines += [f"| {k} | {pm(r['together'])} | {pm(r['bytes'], 0)} |" for k, r in s["selection"].items()]
    if s["uavs"]:
        lines += ["", "| UAVs in the swarm | " + " | ".join(str(n) for n in s["uavs"]) + " |",
                  "|---|" + "---|" * len(s["uavs"]),
                  "| mIoU, mask_swarm | " + " | ".join(pm(r) for r in s["uavs"].values()) + " |"]
    if s["budget"]:
        lines += ["", "| budget per transmission | with peers, mask_swarm | bytes sent | share of the gain kept |",
                  "|---|---|---|---|"]
        for k, r in s["budget"].items():
            kept = pm({k2: 100 * v for k2, v in r["gain_kept"].items() if k2 != "values"}, 0) + " %" \
                if "gain_kept" in r else ""
            lines.append(f"| {k if isinstance(k, str) else f'{k} B'} | {pm(r['together'])} | "
                         f"{pm(r['bytes'], 0)} | {kept} |")
    return "\n".join(lines)


def plot(s: dict, folder: Path) -> list[Path]:
    """PNG plots of the UAV count, the byte budget and DMPG's ξ against sending everything."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    folder.mkdir(parents=True, exist_ok=True)
    written = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        fig.savefig(folder / name, dpi=120)
        plt.close(fig)
        written.append(folder / name)

    if s["uavs"]:
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        n = list(s["uavs"])
        ax.errorbar(n, [s["uavs"][k]["mean"] for k in n], yerr=[s["uavs"][k]["spread"] for k in n], marker="o",
                    capsize=3)
        ax.set(xlabel="UAVs in the swarm", ylabel="mIoU in mask_swarm (%)", xticks=n, title="mIoU against UAV count")
        ax.grid(alpha=0.3)
        save(fig, "ablation_uav_count.png")
    if s["budget"]:
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        pts = [(r["bytes"]["mean"], r["together"]["mean"], r["together"]["spread"]) for k, r in s["budget"].items()
               if k not in ("alone", "none")]
        ax.errorbar([p[0] for p in pts], [p[1] for p in pts], yerr=[p[2] for p in pts], marker="o", capsize=3,
                    label="byte budget")
        ax.axhline(s["budget"]["none"]["together"]["mean"], color="tab:green", ls="--", label="no budget")
        ax.axhline(s["budget"]["alone"]["together"]["mean"], color="tab:red", ls=":", label="alone")
        ax.set(xlabel="bytes per transmission (mean)", ylabel="mIoU in mask_swarm (%)", title="What a budget keeps")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        save(fig, "ablation_budget.png")
    if s["selection"]:
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        for k, r in s["selection"].items():
            ax.errorbar(r["bytes"]["mean"], r["together"]["mean"], xerr=r["bytes"]["spread"],
                        yerr=r["together"]["spread"], marker="s" if k.startswith("full") else "o", capsize=3,
                        label=k.replace("xi=", "ξ = "))
        ax.set(xscale="log", xlabel="bytes per transmission (mean, log)", ylabel="mIoU in mask_swarm (%)",
               title="DMPG against sending everything")
        sizes = [r["bytes"]["mean"] for r in s["selection"].values()]
        ticks = [b for b in (256, 512, 1024, 2048, 4096, 8192, 16384) if min(sizes) / 2 <= b <= 2 * max(sizes)]
        ax.set_xticks(ticks, [f"{b} B" if b < 1024 else f"{b // 1024} KiB" for b in ticks])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        save(fig, "ablation_selection.png")
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mcop_edge.models.ablations", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True, help="folder for the runs, ablations.json and ablations.md")
    p.add_argument("--like", help="model or run folder whose train.json settings every variant shares")
    p.add_argument("--epochs", type=int, default=1)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--max-frames", type=int, default=25)
    p.add_argument("--variants", nargs="+", default=list(COMPRESS) + ["full"], choices=list(COMPRESS) + ["full"])
    p.add_argument("--figures", help="folder for the PNG plots")
    p.add_argument("--max-steps", type=int, help="stop every run after this many steps (smoke runs)")
    args = p.parse_args(argv)
    if args.epochs < 1 or args.max_frames < 1 or any(s < 0 for s in args.seeds):
        p.error("--epochs and --max-frames must be 1 or more, --seeds 0 or more")
    try:
        cfg = AblationConfig(data=args.data, out=args.out, like=args.like, epochs=args.epochs,
                             seeds=tuple(args.seeds), max_frames=args.max_frames, figures=args.figures,
                             variants=tuple(args.variants), shared=shared_settings(args.like),
                             max_steps=args.max_steps)
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
        summary = run_all(cfg, log=lambda m: print(m, file=sys.stderr, flush=True))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(tables(summary, cfg))
    return 0


if __name__ == "__main__":
    sys.exit(main())
