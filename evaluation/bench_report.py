"""`prfusion bench report`: regenerate the measured blocks of docs/BENCHMARKS.md (and of RESULTS.md's
runtime table) from docs/bench/*.jsonl.

The documents are prose written by people around blocks written by this module. A block is

    <!-- bench:KIND [run=N] -->
    ...generated markdown...
    <!-- /bench -->

where KIND names a renderer below (``model``, ``runtime``, ``http``, ``index``, ``index-ivf``,
``index-hnsw``, ``index-stores``, ``http-replicas``) and
``run`` picks a recorded run of that bench (0 = the first, -1 = the latest, the default). Every figure in
a block comes from the JSON a ``prfusion bench ... --record`` run appended, so re-running the bench and
then this command refreshes the document; ``--check`` exits 1 when the document is out of date.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BENCH_DIR = ROOT / "docs" / "bench"
DOCUMENTS = (ROOT / "docs" / "BENCHMARKS.md", ROOT / "docs" / "RESULTS.md")
BLOCK = re.compile(
    r"(<!-- bench:(?P<kind>[\w-]+)(?: run=(?P<run>-?\d+))? -->\n)(?P<body>.*?)(<!-- /bench -->)", re.S
)
PAPER_FPS = {"late-fusion": 95, "prfusion": 65, "prfusion++": 40}  # paper's Table "Runtime", A100
PAPER_GPU_GB = {"late-fusion": 2.0, "prfusion": 2.2, "prfusion++": 2.3}
PAPER_RATIO = {name: PAPER_FPS[name] / PAPER_FPS["late-fusion"] for name in ("prfusion", "prfusion++")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--document",
        type=Path,
        action="append",
        help="markdown file with bench blocks (repeatable; default: docs/BENCHMARKS.md and docs/RESULTS.md)",
    )
    parser.add_argument("--bench-dir", type=Path, default=BENCH_DIR, help="where the .jsonl records are")
    parser.add_argument("--check", action="store_true", help="exit 1 if the document is out of date")


# ---- records -------------------------------------------------------------------------------------


def read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: run the bench with --record first")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def index_runs(rows: list[dict]) -> list[list[dict]]:
    """Index rows grouped into runs: a run starts at its memory-bandwidth row (or a new ``run`` stamp)."""
    runs: list[list[dict]] = []
    for row in rows:
        new_stamp = runs and "run" in row and row.get("run") != runs[-1][0].get("run")
        if not runs or row["index"] == "memory-bandwidth" or new_stamp:
            runs.append([])
        runs[-1].append(row)
    return runs


def pick(runs: list, run: int, what: str) -> object:
    try:
        return runs[run]
    except IndexError:
        raise ValueError(f"{what}: run {run} requested, {len(runs)} recorded") from None


def table(header: list[str], rows: list[list[object]], align: str | None = None) -> str:
    align = align or "|" + "---|" * len(header)
    lines = ["| " + " | ".join(header) + " |", align]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def fmt(value: object, digits: int = 1) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:,.{digits}f}"
    if isinstance(value, int):
        return f"{value:,}"
    return str(value)


def verdict(met: bool) -> str:
    return "met" if met else "missed"


def recorded(entry: dict) -> str:
    """ " Command: `...`, recorded T." for a record that carries them ('' for older records)."""
    parts = []
    if entry.get("command"):
        parts.append(f"Command: `{entry['command']}`")
    if entry.get("recorded_at") or entry.get("date"):
        parts.append(f"recorded {entry.get('recorded_at') or entry.get('date')}")
    return (" " + ", ".join(parts) + ".") if parts else ""


# ---- renderers -----------------------------------------------------------------------------------


def model_runs(bench_dir: Path, bench: str = "model") -> list[dict]:
    """model.jsonl records of one kind: the per-variant table ("model", also records without the key)
    or the runtime comparison of `prfusion bench model --runtime` ("model-runtime")."""
    return [r for r in read_jsonl(bench_dir / "model.jsonl") if r.get("bench", "model") == bench]


def render_model(bench_dir: Path, run: int) -> str:
    report = pick(model_runs(bench_dir), run, "model.jsonl")
    rows = [
        [
            r["variant"],
            r["descriptor_dim"],
            f"{r['parameters'] / 1e6:.2f} M" if "parameters" in r else "–",
            fmt(r["fps_b1"]),
            fmt(r["fps_b16"]),
            fmt(r["network_fps_b16"]),
            fmt(r["preprocess_ms_per_frame"]),
            fmt(r["peak_rss_mib"], 0),
        ]
        for r in report["results"]
    ]
    header = ["variant", "dim", "params", "frames/s b1", "frames/s b16", "network-only frames/s b16"]
    header += ["preprocess ms/frame", "peak RSS MiB"]
    by_variant = {r["variant"]: r for r in report["results"]}
    lines = [
        f"Machine: {report['machine']}, {report['torch_threads']} torch thread(s), 1-minute load average "
        f"{report['load_average_1m_before']} before / {report['load_average_1m_after']} after; frames: "
        f"`{report['frames']}`.{recorded(report)}",
        "",
        table(header, rows),
    ]
    if "late-fusion" in by_variant:
        base = by_variant["late-fusion"]["fps_b16"]
        ratios = [
            f"{name} {by_variant[name]['fps_b16'] / base:.2f} (paper, A100: {paper:.2f})"
            for name, paper in PAPER_RATIO.items()
            if name in by_variant
        ]
        lines += ["", "Cost against late fusion at batch 16 (frames/s ratio): " + "; ".join(ratios) + "."]
    if "prfusion++" in by_variant:
        fps = by_variant["prfusion++"]["fps_b16"]
        verdict = "met" if fps >= 30 else "missed"
        lines += ["", f"Target ≥ 30 frames/s for prfusion++ at batch 16: **{verdict}** ({fps:.1f})."]
    return "\n".join(lines)


def render_runtime(bench_dir: Path, run: int) -> str:
    """The paper's Table "Runtime" next to ours: late fusion, PRFusion, PRFusion++."""
    report = pick(model_runs(bench_dir), run, "model.jsonl")
    by_variant = {r["variant"]: r for r in report["results"]}
    rows = [
        [
            name + (" (MinkLoc++-style)" if name == "late-fusion" else ""),
            fmt(by_variant[name]["fps_b1"]),
            fmt(by_variant[name]["fps_b16"]),
            fmt(by_variant[name]["peak_rss_mib"], 0),
            PAPER_FPS[name],
            PAPER_GPU_GB[name],
        ]
        for name in PAPER_FPS
        if name in by_variant
    ]
    header = ["model", "frames/s (batch 1)", "frames/s (batch 16)", "peak RSS MiB", "paper (A100) FPS"]
    header += ["paper GPU mem. GB"]
    return (
        f"{report['machine']}, {report['torch_threads']} torch thread(s), load average "
        f"{report['load_average_1m_before']} → {report['load_average_1m_after']}.{recorded(report)}\n\n"
        + table(header, rows)
    )


def render_model_runtime(bench_dir: Path, run: int) -> str:
    """eager torch against onnxruntime, side by side in one run (`prfusion bench model --runtime`)."""
    report = pick(model_runs(bench_dir, "model-runtime"), run, "model.jsonl (model-runtime)")
    cols = ("fps_b1", "fps_b8", "fps_b16", "network_fps_b1", "network_fps_b8", "network_fps_b16")
    rows = [
        [r["variant"], r["runtime"], r["threads"], *(fmt(r[c], 2) for c in cols)] for r in report["results"]
    ]
    header = ["variant", "runtime", "threads", "frames/s b1", "frames/s b8", "frames/s b16"]
    header += ["network-only b1", "network-only b8", "network-only b16"]
    by_key = {(r["variant"], r["runtime"], r["threads"]): r for r in report["results"]}
    ratios = [
        f"{v} {t} thread(s) batch {b}: {by_key[(v, 'onnx', t)][f'fps_b{b}'] / r[f'fps_b{b}']:.2f}"
        for (v, runtime, t), r in by_key.items()
        if runtime == "torch" and (v, "onnx", t) in by_key
        for b in (1, 8, 16)
    ]
    lines = [
        f"Machine: {report['machine']}, 1-minute load average {report['load_average_1m_before']} before / "
        f"{report['load_average_1m_after']} after; frames: `{report['frames']}`.{recorded(report)}",
        "",
        table(header, rows),
    ]
    if ratios:
        lines += ["", "onnx / torch frames/s, preprocessing included: " + "; ".join(ratios) + "."]
    return "\n".join(lines)


def render_http(bench_dir: Path, run: int) -> str:
    report = pick(read_jsonl(bench_dir / "http.jsonl"), run, "http.jsonl")
    rows, enroll, ratios = [], [], []
    for r in report["runs"]:
        setting = (
            f"micro-batch {r['micro_batch']}, {r['torch_threads']} thread(s), {r.get('workers', 1)} worker "
            f"{_worker_kind(r)}"
        )
        for q in r["queries"]:
            server = q.get("server_ms", {})
            split = " / ".join(fmt(server.get(k)) for k in ("decode", "descriptor", "search"))
            rows.append(
                [
                    r["micro_batch"],
                    r["torch_threads"],
                    f"{r.get('workers', 1)} {_worker_kind(r)}",
                    q["clients"],
                    fmt(q["p50_ms"]),
                    fmt(q["p99_ms"]),
                    fmt(q["throughput_qps"], 2),
                    fmt(q["frames_per_forward"], 2),
                    fmt(q.get("server_cpu_ms_per_query")),
                    split,
                ]
            )
        enroll.append(f"{setting}: {r['batch_enroll']['frames_per_s']:.2f}")
        ratios.append(f"{setting}: {r['throughput_ratio_16_vs_1']:.2f}")
    header = ["micro-batch", "torch threads", "workers", "clients", "p50 ms", "p99 ms", "queries/s"]
    header += ["frames per forward pass", "server CPU ms / query", "server ms decode / descriptor / search"]
    lines = [
        f"Machine: {report['machine']}, 1-minute load average {report.get('load_average_1m')}; model "
        f"`{report['model']}` (checkpoint {report.get('checkpoint_sha256', '?')}…), index "
        f"{report.get('index')}, {report.get('points_per_frame')} LiDAR points per frame."
        f"{recorded(report)}",
        "",
        table(header, rows),
        "",
        "Batch enrollment, frames/s: " + "; ".join(enroll) + ".",
        "",
        "Throughput at 16 clients ÷ 1 client: " + "; ".join(ratios) + ".",
    ]
    default = _default_run(report)
    if default is not None:
        p50 = next(q["p50_ms"] for q in default["queries"] if q["clients"] == 1)
        ratio = default["throughput_ratio_16_vs_1"]
        setting = (
            f"micro-batch {default['micro_batch']}, {default['torch_threads']} torch thread(s), "
            f"{default.get('workers', 1)} worker {_worker_kind(default)}"
        )
        lines += [
            "",
            f"Default server ({setting}): single-client p50 {p50:.1f} ms "
            f"(aim ≤ 60: **{verdict(p50 <= 60)}**), "
            f"16 ÷ 1 client throughput {ratio:.2f} (aim ≥ 2: **{verdict(ratio >= 2)}**).",
        ]
    return "\n".join(lines)


def _worker_kind(run: dict) -> str:
    """Records from before worker processes (no ``worker_processes``) measured threads; records from
    before ``precision`` ran in fp32."""
    kind = "processes" if run.get("worker_processes", False) else "threads"
    precision = run.get("precision", "fp32")
    return kind if precision == "fp32" else f"{kind}, {precision}"


def _default_run(report: dict) -> dict | None:
    """The run measured with the service's default inference settings, if any."""
    from service.settings import Settings

    fields = Settings.model_fields
    names = ("micro_batch_size", "torch_threads", "workers", "inference_processes", "precision")
    wanted = tuple(fields[name].default for name in names)

    def setting(r: dict) -> tuple:
        return (
            r["micro_batch"],
            r["torch_threads"],
            r.get("workers", 1),
            r.get("worker_processes", False),
            r.get("precision", "fp32"),
        )

    return next((r for r in report["runs"] if setting(r) == wanted), None)


def _index_run(bench_dir: Path, run: int) -> list[dict]:
    return pick(index_runs(read_jsonl(bench_dir / "index.jsonl")), run, "index.jsonl")


def render_index(bench_dir: Path, run: int) -> str:
    """Bandwidth, the store and flat rows, and each ANN's fastest setting with revisit recall ≥ 0.98."""
    rows_in = _index_run(bench_dir, run)
    lines = []
    for row in rows_in:
        if row["index"] == "memory-bandwidth":
            lines.append(
                f"Memory copy bandwidth, 1 thread (read + write): {row['copy_gb_per_s_1thread']} GB/s. "
                f"Machine: {row['machine']}.{recorded(row)}"
            )
    out = []
    for row in rows_in:
        if row["index"] == "store-flat":
            out.append(_summary_row(row, "PlaceStore (SQLite WAL FULL + flat), batches of 64", "exact"))
        elif row["index"] == "flat":
            out.append(_summary_row(row, "FAISS flat", "exact"))
    for kind, param in (("ivf", "ivf_nprobe"), ("hnsw", "ef_search")):
        for places in sorted({r["places"] for r in rows_in if r["index"] == kind}):
            revisit = [
                r for r in rows_in if (r["index"], r["places"], r.get("queries")) == (kind, places, "revisit")
            ]
            good = [r for r in revisit if r["recall_at_1"] >= 0.98]
            best = min(good, key=_p50) if good else max(revisit, key=lambda r: r["recall_at_1"])
            if kind == "ivf":
                name, setting = "IVF-PQ fast-scan + re-rank", f"nprobe {best[param]}/{best['ivf_nlist']}"
            else:
                name, setting = f"HNSW M={best['hnsw_m']}", f"efSearch {best[param]}"
            out.append(_summary_row(best, name, setting))
    out.sort(key=lambda r: int(r[0].replace(",", "")))
    header = ["places", "layer", "setting", "add/s", "single query p50 ms", "p99 ms", "scan GB/s"]
    header += ["revisit recall@1", "memory MB"]
    lines += ["", table(header, out, "|---:|---|---|---:|---:|---:|---:|---:|---:|")]
    for r in (r for r in rows_in if r["index"] == "store-flat"):
        lines += [
            "",
            f"PlaceStore {r['places']:,}: snapshot {r['snapshot_s']} s ({r['snapshot_bytes']:,} bytes), "
            f"reopen from snapshot {r['reopen_from_snapshot_s']} s, "
            f"section search p50 {r['section_search_ms_p50']} ms.",
        ]
    ivf_1m = [
        r for r in rows_in if r["index"] == "ivf" and r["places"] >= 1_000_000 and r["queries"] == "revisit"
    ]
    default = [r for r in ivf_1m if r["ivf_nprobe"] == r.get("default_nprobe")]
    if default:
        r = default[0]
        met = r["search_ms_p50"] <= 2 and r["recall_at_1"] >= 0.98
        lines += [
            "",
            f"Target at {r['places']:,} places, ANN single query p50 ≤ 2 ms with recall@1 ≥ 0.98 (revisit "
            f"queries): **{'met' if met else 'missed'}** by the store default (nprobe {r['ivf_nprobe']} of "
            f"{r['ivf_nlist']} cells): {r['search_ms_p50']:.3f} ms, recall@1 {r['recall_at_1']}.",
        ]
    return "\n".join(lines)


def _p50(row: dict) -> float:
    return row["search_ms_p50"]


def _summary_row(row: dict, layer: str, setting: str) -> list[str]:
    recall = "1.0" if row["index"] in ("flat", "store-flat") else fmt(row["recall_at_1"], 3)
    return [
        fmt(row["places"]),
        layer,
        setting,
        fmt(row["add_per_s"]),
        fmt(row["search_ms_p50"], 3),
        fmt(row["search_ms_p99"], 3),
        fmt(row.get("scan_gb_per_s"), 2),
        recall,
        fmt(row.get("memory_mb")),
    ]


def _sweep(bench_dir: Path, run: int, kind: str, param: str, build: Callable[[dict], str]) -> str:
    rows_in = [r for r in _index_run(bench_dir, run) if r["index"] == kind]
    if not rows_in:
        return f"(no {kind} rows in index.jsonl run {run})"
    rows = []
    keys = sorted({(r["places"], r[param]) for r in rows_in})
    for places, value in keys:
        pair = {r["queries"]: r for r in rows_in if r["places"] == places and r[param] == value}
        first = next(iter(pair.values()))
        cells = [fmt(places), build(first), fmt(first["memory_mb"]), value]
        for name in ("random", "revisit"):
            r = pair.get(name)
            cells += (
                [fmt(r["recall_at_1"], 3), fmt(r["search_ms_p50"], 3), fmt(r["search_ms_p99"], 3)]
                if r
                else ["–"] * 3
            )
        rows.append(cells)
    header = [
        "places",
        "index (build s)",
        "memory MB",
        {"ivf_nprobe": "nprobe", "ef_search": "efSearch"}[param],
    ]
    header += ["random: recall@1", "random: p50 ms", "random: p99 ms"]
    header += ["revisit: recall@1", "revisit: p50 ms", "revisit: p99 ms"]
    return table(header, rows, "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")


def render_index_ivf(bench_dir: Path, run: int) -> str:
    return _sweep(bench_dir, run, "ivf", "ivf_nprobe", lambda r: f"{r['ivf']} ({r['build_s']})")


def render_index_hnsw(bench_dir: Path, run: int) -> str:
    return _sweep(
        bench_dir,
        run,
        "hnsw",
        "ef_search",
        lambda r: f"M={r['hnsw_m']}, efC={r['ef_construction']} ({r['build_s']})",
    )


def store_runs(rows: list[dict]) -> list[list[dict]]:
    """``bench index --store`` rows grouped into runs: a run starts at its first store-embedded row."""
    runs: list[list[dict]] = []
    for row in rows:
        starts = row["index"] == "store-embedded" and (not runs or runs[-1][-1]["index"] != "store-embedded")
        if not runs or starts:
            runs.append([])
        runs[-1].append(row)
    return runs


def render_index_stores(bench_dir: Path, run: int) -> str:
    """Whole place stores side by side (``prfusion bench index --store embedded,milvus``)."""
    rows_in = pick(store_runs(read_jsonl(bench_dir / "index-stores.jsonl")), run, "index-stores.jsonl")
    embedded = next((r for r in rows_in if r["index"] == "store-embedded"), None)
    base = embedded["search_ms_p50"] if embedded else None
    rows = []
    for r in rows_in:
        ratio = f"{r['search_ms_p50'] / base:.1f}×" if base else "–"
        tick = f", tick {r['time_tick_ms']} ms" if r.get("time_tick_ms") and r.get("consistency") else ""
        if r.get("consistency") == "CommitWait" and r.get("graceful_ms") is not None:
            tick = f" (writes +{r['graceful_ms']} ms){tick}"
        settings = ", ".join(f"{k.rsplit('.', 1)[-1]} {v}" for k, v in (r.get("milvus_config") or {}).items())
        index = r.get("store_index_type") or "–"
        if settings:
            index += f" ({settings})"
        rows.append(
            [
                r["index"].removeprefix("store-"),
                index,
                (r.get("consistency") or "–") + tick,
                fmt(r["places"]),
                fmt(r["add_per_s"]),
                fmt(r["search_ms_p50"], 2),
                fmt(r["search_ms_p99"], 2),
                fmt(r.get("section_search_ms_p50"), 2),
                fmt(r["recall_at_1"], 3),
                ratio,
                fmt(r.get("rpc_floor_ms_p50"), 2),
                fmt(r.get("server_rss_mb")),
            ]
        )
    text = table(
        [
            "store",
            "index",
            "consistency",
            "places",
            f"add/s (batches of {rows_in[0].get('add_batch', 64)})",
            "query p50 ms",
            "query p99 ms",
            "section query p50 ms",
            "recall@1 (revisit)",
            "p50 vs embedded",
            "RPC round trip p50 ms",
            "Milvus RSS MB",
        ],
        rows,
    )
    # the levels that keep "acknowledged by one replica, found by the next query on any replica"
    strong = [
        r
        for r in rows_in
        if r["index"] == "store-milvus" and r.get("consistency") in ("CommitWait", "Strong")
    ]
    if base and strong:
        verdicts = [
            f"{r['store_index_type']} at {r['consistency']}: p50 "
            f"{r['search_ms_p50'] / base:.1f}× the embedded store's "
            f"(target 3×: {verdict(r['search_ms_p50'] <= 3 * base)}), recall@1 "
            f"{fmt(r['recall_at_1'], 3)} (target 0.98: {verdict(r['recall_at_1'] >= 0.98)})"
            for r in strong
        ]
        text += (
            f"\n\nAt {fmt(strong[0]['places'])} places against issue 21's targets (set at 100,000), "
            "Milvus at the consistency levels that keep what one replica acknowledged visible to "
            "the next query on any replica (CommitWait, Strong): "
            + "; ".join(verdicts)
            + f". Machine: {rows_in[0].get('machine')}."
        )
    return text


def render_http_replicas(bench_dir: Path, run: int) -> str:
    """``prfusion bench http --replicas ...``: 1 and 2 API replicas over one store; p50 against the
    embedded store's single replica at the same client count."""
    report = pick(read_jsonl(bench_dir / "http-replicas.jsonl"), run, "http-replicas.jsonl")
    base = {
        level["clients"]: level["p50_ms"]
        for setup in report["setups"]
        if setup["store"] == "embedded" and setup["replicas"] == 1
        for level in setup["queries"]
    }
    rows = []
    for setup in report["setups"]:
        for level in setup["queries"]:
            reference = base.get(level["clients"])
            rows.append(
                [
                    setup["store"],
                    setup["replicas"],
                    setup["index"],
                    fmt(setup.get("places", setup["batch_enroll"].get("frames"))),
                    fmt(setup["batch_enroll"]["frames_per_s"], 2),
                    level["clients"],
                    fmt(level["p50_ms"]),
                    fmt(level["p99_ms"]),
                    fmt(level["throughput_qps"], 2),
                    f"{level['p50_ms'] / reference:.2f}×" if reference else "–",
                    fmt(level["server_ms"].get("search")),
                    level["errors"],
                ]
            )
    header = ["store", "replicas", "index", "places", "enrol frames/s", "clients", "p50 ms", "p99 ms"]
    header += ["queries/s", "p50 vs embedded", "server search ms (median)", "errors"]
    verdicts = [
        f"{setup['replicas']} replica{'s' if setup['replicas'] > 1 else ''}, {level['clients']} "
        f"client{'s' if level['clients'] > 1 else ''}: p50 {level['p50_ms'] / base[level['clients']]:.2f}× "
        f"(target 3×: {verdict(level['p50_ms'] <= 3 * base[level['clients']])})"
        for setup in report["setups"]
        if setup["store"] == "milvus"
        for level in setup["queries"]
        if base.get(level["clients"])
    ]
    acceptance = (
        f"\n\nEnd to end at {fmt(report['setups'][0].get('places', 0))} places, Milvus against the embedded "
        "store at the same client count: " + "; ".join(verdicts) + "."
        if verdicts
        else ""
    )
    return (
        table(header, rows)
        + acceptance
        + (
            f"\n\nModel {report['model']} ({report['checkpoint']}), one inference worker per replica, "
            f"Milvus time tick {report['milvus_time_tick_ms']} ms; {report['machine']}, load average "
            f"{report['load_average_1m']}.{recorded(report)}"
        )
    )


RENDERERS: dict[str, Callable[[Path, int], str]] = {
    "http-replicas": render_http_replicas,
    "index-stores": render_index_stores,
    "model": render_model,
    "runtime": render_runtime,
    "model-runtime": render_model_runtime,
    "http": render_http,
    "index": render_index,
    "index-ivf": render_index_ivf,
    "index-hnsw": render_index_hnsw,
}


def regenerate(text: str, bench_dir: Path) -> str:
    def replace(match: re.Match) -> str:
        kind = match["kind"]
        if kind not in RENDERERS:
            raise ValueError(f"unknown bench block {kind!r}; known: {', '.join(RENDERERS)}")
        body = RENDERERS[kind](bench_dir, int(match["run"] or -1))
        return f"{match.group(1)}{body}\n{match.group(5)}"

    return BLOCK.sub(replace, text)


def main(args: argparse.Namespace) -> int:
    stale = 0
    for document in args.document or DOCUMENTS:
        text = document.read_text()
        blocks = len(BLOCK.findall(text))
        new = regenerate(text, args.bench_dir)
        if not args.check:
            document.write_text(new)
            print(
                f"bench report: {blocks} blocks of {document} regenerated from {args.bench_dir}",
                file=sys.stderr,
            )
        elif new != text:
            stale += 1
            print(f"{document} is out of date: run `prfusion bench report`", file=sys.stderr)
        else:
            print(f"{document}: {blocks} bench blocks up to date", file=sys.stderr)
    return 1 if stale else 0
