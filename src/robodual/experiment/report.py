"""`robodual experiment report DIR`: results.json and one self-contained report.html (figures as
inline base64 PNG, episode videos as the evaluation's own H.264 MP4s inline, no script, nothing
fetched from a network).

Sections: the claims C1-C4, success per policy x task (Wilson 95% intervals), bar plots per task,
data-efficiency curves, ablations, paraphrase robustness, control rate and tick latency
(`bench dual`), the first episode of each policy x task, the configuration, and the machine with
the steps' wall and CPU time.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_json, atomic_write_text
from .results import PAPER_SPEEDUP, cell, gather, paired


def _fig_png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _img(b64: str, alt: str, mime: str = "image/png", cls: str = "plot") -> str:
    return f'<img class="{cls}" alt="{html.escape(alt)}" src="data:{mime};base64,{b64}">'


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _main_policies(res: dict) -> list[str]:
    return [p["name"] for p in res["config"]["policies"] if not p["ablates"]]


def bar_plot(res: dict) -> str | None:
    """Success per policy, one panel per task (and overall), at the largest data size."""
    size, tasks = max(res["sizes"]), res["tasks"] + ["overall"]
    policies = [p["name"] for p in res["config"]["policies"] if cell(res, p["name"], size)]
    if not policies:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(tasks), figsize=(2.6 * len(tasks) + 1, 3.2), sharey=True, squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, task in zip(axes[0], tasks):
        for i, p in enumerate(policies):
            c = cell(res, p, size, task)
            if c is None:
                continue
            err = [[c["pc_success"] - c["ci95"][0]], [c["ci95"][1] - c["pc_success"]]]
            ax.bar(i, c["pc_success"], yerr=err, color=colors[i % len(colors)], capsize=3, label=p)
        ax.set_title(task, fontsize=9)
        ax.set_xticks([])
        ax.set_ylim(0, 105)
    axes[0][0].set_ylabel(f"success % ({size} demos/task)")
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1))
    return _fig_png(fig)


def efficiency_plot(res: dict) -> str | None:
    """Success vs demonstrations per task, one line per policy, one panel per task and overall."""
    sizes, tasks = res["sizes"], ["overall"] + res["tasks"]
    policies = [p for p in _main_policies(res) if sum(cell(res, p, n) is not None for n in sizes) > 1]
    if len(sizes) < 2 or not policies:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(tasks), figsize=(2.8 * len(tasks) + 1, 3.2), sharey=True, squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for p in policies:
            pts = [(n, c) for n in sizes if (c := cell(res, p, n, task))]
            xs = [n for n, _ in pts]
            ys = np.array([c["pc_success"] for _, c in pts])
            ax.plot(xs, ys, marker="o", label=p)
            ax.fill_between(xs, [c["ci95"][0] for _, c in pts], [c["ci95"][1] for _, c in pts], alpha=0.12)
        ax.set_xscale("log")
        ax.set_xticks(sizes)
        ax.set_xticklabels([str(n) for n in sizes])
        ax.set_xticks([], minor=True)  # a log axis within one decade labels its minor ticks (4x10^0 ...)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("demos per task")
        ax.set_ylim(0, 105)
    axes[0][0].set_ylabel("success %")
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1))
    return _fig_png(fig)


def latency_plot(bench: dict) -> str | None:
    ticks = bench.get("tick_ms_per_tick")
    if not ticks:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3))
    ax.hist(ticks, bins=min(50, max(5, len(ticks) // 5)), color="#4c72b0")
    for q, style in (("p50", "-"), ("p99", "--")):
        v = bench["latency_ms"]["dual_tick"].get(q)
        if v is not None:
            ax.axvline(v, color="k", linestyle=style, linewidth=1, label=f"{q} {v:.1f} ms")
    ax.set_xlabel("control tick latency (ms)")
    ax.set_ylabel("ticks")
    ax.legend(fontsize=8)
    return _fig_png(fig)


def episode_video(path: Path) -> str | None:
    """The episode's MP4 (what `robodual eval` recorded, H.264), base64, or None when it is missing
    or not an MP4. Embedded as it is: a 300-step episode is ~60-160 KB, about 1/25 of a GIF of it,
    and nothing is re-encoded."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    if data[4:8] != b"ftyp":  # an ISO media file starts with its ftyp box
        return None
    return base64.b64encode(data).decode()


def _video(b64: str, title: str, width: int = 256) -> str:
    return (f'<video class="ep" style="width:{int(width)}px" title="{html.escape(title)}" autoplay muted loop playsinline controls '
            f'preload="auto" src="data:video/mp4;base64,{b64}"></video>')


def _pc(c: dict | None) -> str:
    if c is None:
        return '<td class="na">-</td>'
    lo, hi = c["ci95"]
    return (f'<td>{c["pc_success"]:.1f}% <span class="ci">[{lo:.1f}, {hi:.1f}]</span>'
            f'<span class="n"> {c["successes"]}/{c["n"]}</span></td>')


def _table(head: list[str], rows: list[str], cls: str = "") -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    # a table wider than the page scrolls inside its box instead of widening the page
    return (f'<div class="scroll"><table class="{cls}"><thead><tr>{th}</tr></thead><tbody>{"".join(rows)}'
            f"</tbody></table></div>")


def _claims_html(res: dict) -> str:
    cl, rows = res["claims"], []

    def verdict(c: dict) -> str:
        if not c["measured"]:
            return '<td class="na">not measured</td>'
        v = c["verdict"]
        cls = {"holds": "yes", "does not hold": "no"}.get(v, "na")
        return f'<td class="{cls}">{v}</td>'

    c1, c2, c3, c4 = cl["C1"], cl["C2"], cl["C3"], cl["C4"]
    d1 = (f"{c1['dual']} (dual) {c1['dual_pc']:.1f}% vs {c1['specialist']} (specialist-only) "
          f"{c1['specialist_pc']:.1f}%, {c1['generalist']} (generalist-only) {c1['generalist_pc']:.1f}% at {c1['size']} demos/task; intervals "
          f"{'separated' if c1['separated'] else 'overlap'}"
          + "".join(f"; paired against {who}: {t['only_a']} episodes only the dual policy solved, "
                    f"{t['only_b']} only {who}, McNemar p = {t['p_value']:.2g}"
                    for who, t in (("specialist-only", c1.get("paired_specialist")),
                                   ("generalist-only", c1.get("paired_generalist"))) if t)
          ) if c1["measured"] else "needs dual, specialist and generalist policies"
    d2 = ("; ".join(f"{p}: {v['small_pc']:.1f}% at {c2['small']} vs {v['large_pc']:.1f}% at {c2['large']}"
                    + (f" (kept {100 * v['retained']:.0f}%)" if v["retained"] is not None else "")
                    for p, v in c2["retention"].items())) if c2["measured"] else "needs two data sizes"
    d3 = (f"{c3['control_hz']:.1f} Hz vs {c3['generalist_only_hz']:.2f} Hz: {c3['ratio']:.1f}x "
          f"(paper: {PAPER_SPEEDUP}x)") if c3["measured"] else "bench disabled"
    d4 = ("; ".join(f"without {r['source']}: {0.0 - r['drop']:+.1f} points" for r in c4["ablations"] if r["source"])
          + f"; largest drop: {c4['largest_drop_source']}") if c4["measured"] else \
        "needs dual ablations that switch a conditioning source off"
    for key, c, detail in (("C1", c1, d1), ("C2", c2, d2), ("C3", c3, d3), ("C4", c4, d4)):
        rows.append(f"<tr><td>{key}</td><td>{html.escape(c['claim'])}</td>{verdict(c)}<td>{html.escape(detail)}</td></tr>")
    return _table(["", "claim (paper section 4)", "here", "measured"], rows, "claims")


def _success_html(res: dict) -> str:
    tasks, spec = res["tasks"], res["instructions"][0]
    rows = []
    for p in res["config"]["policies"]:
        for n in res["sizes"]:
            if cell(res, p["name"], n) is None:
                continue
            cells = "".join(_pc(cell(res, p["name"], n, t)) for t in tasks + ["overall"])
            rows.append(f"<tr><th>{html.escape(p['name'])}</th><td>{p['kind']}</td><td>{n}</td>{cells}</tr>")
    return (f"<p>Instructions: <code>{html.escape(spec)}</code>. Success % with the Wilson 95% interval and "
            f"successes / episodes.</p>" + _table(["policy", "kind", "demos/task"] + tasks + ["overall"], rows))


def _ablation_html(res: dict) -> str:
    c4 = res["claims"]["C4"]
    if not c4["ablations"]:
        return '<p class="na">No ablation policies (policies with <code>ablates</code>) were evaluated.</p>'
    rows = []
    for r in c4["ablations"]:
        base = cell(res, r["ablates"], c4["size"])
        rows.append(f"<tr><th>{html.escape(r['label'])}</th><td>{html.escape(r['ablates'])}</td>"
                    f"<td>{html.escape(r['source'] or '-')}</td>{_pc(base)}"
                    f"{_pc(cell(res, r['policy'], c4['size']))}<td>{0.0 - r['drop']:+.1f}</td>"
                    f"<td>{'yes' if r['separated'] else 'no'}</td><td>{_paired_cell(r.get('paired'))}</td></tr>")
    return (f"<p>At {c4['size']} demonstrations per task. C4 counts the rows that switch a conditioning "
            "source off. Paired: on the episodes both ran (same task and seed), how many only the ablation "
            "solved / only its base solved, and the exact McNemar p-value.</p>"
            + _table(["ablation", "of", "source off", "base", "ablated", "change (points)", "intervals separated",
                      "paired"], rows))


def _paired_cell(t: dict | None) -> str:
    if not t:
        return "-"
    return f"{t['only_a']} / {t['only_b']}, p = {t['p_value']:.2g}"


def _robustness_html(res: dict) -> str:
    sets, size = res["instructions"], max(res["sizes"])
    if len(sets) < 2:
        return '<p class="na">Only one instruction set was evaluated.</p>'
    rows = []
    for p in res["config"]["policies"]:
        cells = [cell(res, p["name"], size, "overall", s) for s in sets]
        if any(c is not None for c in cells):
            gaps = [_paired_cell(paired(res, p["name"], p["name"], size, sets[0], s)) for s in sets[1:]]
            rows.append(f"<tr><th>{html.escape(p['name'])}</th>{''.join(_pc(c) for c in cells)}"
                        + "".join(f"<td>{g}</td>" for g in gaps) + "</tr>")
    out = (f"<p>Overall success at {size} demonstrations per task, per instruction set. A column "
           f"\"{html.escape(sets[0])} / other\" counts the episodes (same task and seed) that only "
           f"{html.escape(sets[0])} solved / only the other set, with the exact McNemar p-value.</p>"
           + _table(["policy"] + sets + [f"{sets[0]} / {s}" for s in sets[1:]], rows))
    return out + _opposite_html(res)


def _scenes_html(res: dict) -> str:
    """Overall success per policy on each scene variation against the primary scene (same seeds)."""
    from .results import scene_paired

    names = res.get("scene_names") or ["clean"]
    if len(names) < 2:
        return '<p class="na">Only one scene was evaluated (eval.scenes).</p>'
    size = max(res["sizes"])
    rows = []
    for p in res["config"]["policies"]:
        base = cell(res, p["name"], size)
        found = {r["scene"]: r for r in res.get("scenes", []) if (r["policy"], r["size"]) == (p["name"], size)}
        if base is None and not found:
            continue
        cells = [_pc(base)] + [_pc(found.get(n)) for n in names[1:]]
        tests = [f"<td>{_paired_cell(scene_paired(res, p['name'], n))}</td>" for n in names[1:]]
        rows.append(f"<tr><th>{html.escape(p['name'])}</th>{''.join(cells)}{''.join(tests)}</tr>")
    head = ["policy"] + names + [f"{names[0]} / {n}" for n in names[1:]]
    return (f"<p>Overall success at {size} demonstrations per task on each scene (docs/generalization.md), the "
            f"same seeds as the {html.escape(names[0])} scene. A column \"{html.escape(names[0])} / scene\" counts "
            "the episodes only the first solved / only the varied scene, with the exact McNemar p-value.</p>"
            + _table(head, rows))


def _opposite_html(res: dict) -> str:
    """How often a shared scene told its opposite task's instructions got the scene's task done."""
    rows_in = res.get("opposite") or []
    if not rows_in:
        return ""
    scenes = list(dict.fromkeys(r["scene"] for r in rows_in))
    rows = []
    for key in dict.fromkeys((r["policy"], r["size"], r["instructions"]) for r in rows_in):
        by = {r["scene"]: r for r in rows_in if (r["policy"], r["size"], r["instructions"]) == key}
        cells = "".join(
            (f'<td>{by[sc]["pc_opposite"]:.1f}% <span class="ci">[{by[sc]["ci95"][0]:.1f}, {by[sc]["ci95"][1]:.1f}]'
             f'</span> <span class="n">{by[sc]["opposite"]}/{by[sc]["n"]}</span></td>') if sc in by
            else '<td class="na">-</td>' for sc in scenes)
        rows.append(f"<tr><th>{html.escape(key[0])}</th><td>{html.escape(str(key[2]))}</td>{cells}</tr>")
    head = ["policy", "instructions"] + [s if s == "overall" else f"{s} scene" for s in scenes]
    return ("<h3>Doing the opposite task</h3><p>Each shared scene (the drawer, door or window that one "
            "task opens and the other closes) run with its opposite task's instructions: how often the "
            "policy did the scene's task instead of what it was told (lower is better).</p>"
            + _table(head, rows))


def _bench_html(res: dict) -> str:
    b = res["bench"]
    if b is None:
        return '<p class="na">The control-rate benchmark was not run.</p>'
    lat = b["latency_ms"]
    rows = [f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>" for k, v in (
        ("dual control rate", f"{b['control_hz']} Hz ({b['ticks']} ticks in {b['seconds']} s)"),
        ("generalist alone, one action per call", f"{b['generalist_only_hz']} Hz"),
        ("ratio", f"{b['ratio']}x (paper: {PAPER_SPEEDUP}x)"),
        ("generalist alone, whole chunk per call", f"{b['generalist_only_chunk_hz']} Hz ({b['ratio_vs_chunk']}x)"),
        ("tick latency (ms)", json.dumps(lat["dual_tick"])),
        ("specialist step alone (ms)", json.dumps(lat["specialist_alone"])),
        ("generalist call beside control (ms)", json.dumps(lat["generalist_call_in_dual"])),
        ("generalist output age (ticks)", json.dumps(b["age_ticks"])),
        ("generalist", f"{b['generalist']['source']}, {b['generalist']['params']:,} parameters"),
        ("specialist", f"{b['specialist']['preset']} preset, {b['specialist']['params']:,} parameters"),
        ("threads", json.dumps(b["threads"])),
    )]
    fig = latency_plot(b)
    return _table(["", ""], rows, "kv") + (_img(fig, "tick latency histogram") if fig else
                                           '<p class="na">bench.json has no per-tick latencies.</p>')


#: the page's content width in pixels (CSS body max-width less its padding) and the first column's
PAGE_WIDTH, NAME_COLUMN = 1168, 150


def video_width(n_tasks: int) -> int:
    """The width in pixels of each episode video, so that one row of `n_tasks` videos beside the
    policy's name fits the page: 256 (the evaluation's video size) down to 96 for many tasks."""
    return max(96, min(256, (PAGE_WIDTH - NAME_COLUMN) // max(1, n_tasks) - 18))  # 18: cell padding, borders


def _videos_html(res: dict, root: Path) -> str:
    size, spec = max(res["sizes"]), res["instructions"][0]
    width = video_width(len(res["tasks"]))
    rows = []
    for p in res["config"]["policies"]:
        cells = []
        for t in res["tasks"]:
            c = cell(res, p["name"], size, t, spec)
            video = episode_video(root / c["video"]) if c and c["video"] else None
            title = f"{p['name']} {t}"
            cells.append(f"<td>{_video(video, title, width)}</td>" if video else '<td class="na">no video</td>')
        if any("<video" in x for x in cells):
            rows.append(f"<tr><th>{html.escape(p['name'])}</th>{''.join(cells)}</tr>")
    if not rows:
        if not res["config"].get("eval", {}).get("videos"):
            return '<p class="na">No episode videos were recorded (eval.videos = 0).</p>'
        return ('<p class="na">No episode videos are in this directory: results restored from the committed '
                'result store carry none (the videos stay in the experiment directory that ran them).</p>')
    return f"<p>First evaluation episode, {size} demos/task.</p>" + _table(["policy"] + res["tasks"], rows, "videos")


def _machine_html(res: dict) -> str:
    m = res["machine"]
    rows = [f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>" for k, v in (
        ("CPU", f"{m['cpu']} ({m['cpu_count']} logical cores)"), ("torch", m["torch"]), ("python", m["python"]),
        ("platform", m["platform"]), ("step threads", m["step_threads"] or "torch default"),
        ("step devices", ", ".join(m["step_devices"]) or "-"),
        ("steps finished", f"{len(res['steps'])} (not finished: {len(res['missing_steps'])})"),
        ("wall time of the steps", f"{res['wall_time_s']:.1f} s"), ("CPU time of the steps", f"{res['cpu_time_s']:.1f} s"),
    )]
    steps = [f"<tr><td>{html.escape(s['title'])}</td><td>{s['elapsed_s']:.1f}</td><td>{s['cpu_s']:.1f}</td></tr>"
             for s in res["steps"]]
    return _table(["", ""], rows, "kv") + "<h3>Steps</h3>" + _table(["step", "wall s", "CPU s"], steps)


CSS = """body{font-family:sans-serif;margin:2em auto;max-width:1200px;color:#222;padding:0 1em}
h1{margin-bottom:.2em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.6em 0;font-size:13px}th,td{border:1px solid #ddd;padding:4px 8px;text-align:left;vertical-align:top}
thead th{background:#f3f3f3}.ci,.n{color:#777;font-size:11px}.na{color:#999}.yes{background:#e3f4e3}.no{background:#f8e1e1}td.yes,td.no{white-space:nowrap}
img.plot{max-width:100%;display:block;margin:.6em 0}video.ep{width:256px;display:block}div.scroll{overflow-x:auto;max-width:100%}
pre{background:#f7f7f7;padding:.8em;overflow:auto;font-size:12px;max-height:30em}"""


def render_html(res: dict, root: Path) -> str:
    bar, eff = bar_plot(res), efficiency_plot(res)
    sections = [
        ("Claims", _claims_html(res)),
        ("Success per policy and task", _success_html(res)),
        ("Success per task", _img(bar, "success per task") if bar else '<p class="na">No evaluation finished.</p>'),
        ("Data efficiency", _img(eff, "data efficiency") if eff else '<p class="na">Needs two data sizes.</p>'),
        ("Ablations", _ablation_html(res)),
        ("Paraphrase robustness", _robustness_html(res)),
        ("Scene variations", _scenes_html(res)),
        ("Control rate and latency", _bench_html(res)),
        ("First episodes", _videos_html(res, root)),
        ("Configuration", f"<pre>{html.escape(json.dumps(res['config'], indent=2))}</pre>"),
        ("Machine and cost", _machine_html(res)),
    ]
    body = "".join(f'<section id="s{i}"><h2>{html.escape(t)}</h2>{b}</section>' for i, (t, b) in enumerate(sections))
    note = (f'<p class="no">{len(res["missing_steps"])} step(s) have not finished; their results are missing.</p>'
            if res["missing_steps"] else "")
    if res.get("restored_steps"):
        note += (f'<p class="na">{len(res["restored_steps"])} result(s) come from the committed result store '
                 "(measured earlier, possibly on another machine; see Machine and cost).</p>")
    if res.get("stale_results"):
        items = "".join(f"<li>{html.escape(str(s['title']))} ({html.escape(s['dir'])}): {html.escape(s['reason'])}</li>"
                        for s in res["stale_results"])
        note += (f'<p class="no">{len(res["stale_results"])} stored result(s) are stale and were not used; '
                 f"they are rerun:</p><ul>{items}</ul>")
    if res.get("only"):
        note += (f'<p class="na">The last run was limited to {html.escape(", ".join(res["only"]))} (--only) and '
                 "what they need; the report shows every step of the config that has finished.</p>")
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(res["name"])}</title>'
            f'<style>{CSS}</style></head><body><h1>{html.escape(res["name"])}</h1>'
            f'<p>robodual experiment report: {len(res["config"]["policies"])} policies, tasks '
            f'{html.escape(", ".join(res["tasks"]))}, {", ".join(map(str, res["sizes"]))} demonstrations per task.</p>'
            f"{note}{body}</body></html>")


def write_report(root: str | Path) -> Path:
    """Write DIR/results.json and DIR/report.html (atomically); returns the report's path."""
    root = Path(root)
    if not (root / "plan.json").is_file():
        raise FileNotFoundError(f"{root} is not an experiment directory (no plan.json): run robodual experiment run first")
    res = gather(root)
    atomic_write_json(res, root / "results.json")
    atomic_write_text(root / "report.html", render_html(res, root))
    return root / "report.html"
