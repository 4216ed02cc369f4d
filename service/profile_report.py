"""The readable tables of `mcop-edge profile` (the JSON report holds the same and more)."""

from __future__ import annotations

from .profile import GRAPH_STAGES, STAGES

ROWS = (*STAGES, "graphs", "end_to_end")
COLUMNS = ("min", "p50", "p90", "p95", "p99", "max")


def render(report: dict) -> str:
    lines = [f"mcop-edge profile: {report['source']}, {report['peers']} peer(s), {report['runs']} runs "
             f"({report['warmup']} warm-up), {report['threads']} intra-op thread(s) ({_pool(report)}), "
             f"matmul {report['matmul_gflops']:.0f} GFLOP/s, peak RSS {report['peak_rss_mib']:,.0f} MiB"]
    models = report["models"]
    if len(models) > 1:
        lines += ["", _side_by_side(models)]
    for m in models:
        lines += ["", *_model(m, report)]
    return "\n".join(lines)


def _pool(report: dict) -> str:
    if report["thread_pool"] == "shared":
        return "one shared pool"
    return f"a pool per session, spinning {'on' if report['allow_spinning'] else 'off'}"


def _side_by_side(models: list[dict]) -> str:
    names = [m["folder"] for m in models]
    width = max(12, *(len(n) for n in names))
    rows = [f"{'p50 ms':<12}" + "".join(f" {n:>{width}}" for n in names)]
    for r in ROWS:
        rows.append(f"{_label(r):<12}" + "".join(f" {m['stages_ms'][r]['p50']:>{width}.2f}" for m in models))
    base = models[0]["stages_ms"]["end_to_end"]["p50"]
    rows.append(f"{'vs first':<12}" + "".join(f" {base / m['stages_ms']['end_to_end']['p50']:>{width - 1}.2f}×"
                                              for m in models))
    return "\n".join(rows)


def _label(stage: str) -> str:
    return stage.replace("_", " ")


def _model(m: dict, report: dict) -> list[str]:
    lines = [f"model {m['folder']}  {m['precision']}  fingerprint {m['fingerprint'][:8]}…  providers "
             f"{', '.join(m['providers'])}  cold start {m['cold_start_s']:.2f} s  process RSS "
             f"{m['rss_after_load_mib']:,.0f} MiB after loading it, {m['rss_after_runs_mib']:,.0f} MiB after the runs",
             f"{'stage (ms)':<12}" + "".join(f"{c:>9}" for c in COLUMNS) + f"{'mean ± std':>18}"]
    for r in ROWS:
        s = m["stages_ms"][r]
        lines.append(f"{_label(r):<12}" + "".join(f"{s[c]:>9.2f}" for c in COLUMNS)
                     + f"{s['mean']:>11.2f} ± {s['std']:<5.2f}")
    share = m["overhead_share_p50"]
    lines.append(f"around the graphs: p50 {m['overhead_ms']['p50']:.2f} ms = {100 * share:.1f} % of the graph time")
    lines.append(f"{'graph':<9}{'GFLOP':>16}{'floor ms':>10}{'p50 ms':>9}{'× floor':>9}{'GFLOP/s':>9}"
                 f"{'cold s':>8}  top operators (share of kernel time)")
    for g in GRAPH_STAGES:
        x = m["graphs"][g]
        ops = ", ".join(f"{o['op']} {100 * o['share']:.0f} %" for o in x["top_ops"][:4])
        lines.append(f"{g:<9}{x['dense_gflop']:>8.3f} + {x['other_gflop']:.3f}{x['floor_ms']:>10.2f}"
                     f"{m['stages_ms'][g]['p50']:>9.2f}{x['p50_over_floor']:>8.1f}×{x['achieved_gflops']:>9.1f}"
                     f"{x['cold_start_s']:>8.2f}  {ops}")
    t = m["bytes_per_transmission"]
    budget = f"budget {t['budget']:,} B" if t["budget"] else "no budget"
    lines.append(f"bytes per transmission (ξ {t['threshold']}, {budget}, {t['requested_cells']} cells requested): "
                 f"fp16 mean {t['fp16']['mean']:,.0f} B {t['fp16']['per_peer']}, int8 mean {t['int8']['mean']:,.0f} B "
                 f"{t['int8']['per_peer']}")
    if "torch" in m:
        parts = [f"{g} {m['torch'][g]['p50']:.2f} ms (onnxruntime {m['torch'][g]['ort_speedup_p50']:.2f}×)"
                 for g in GRAPH_STAGES]
        lines.append("PyTorch eager p50: " + ", ".join(parts))
    return lines
