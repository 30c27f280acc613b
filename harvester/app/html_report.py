"""One self-contained HTML page per harvest (``harvester report --html``) or evaluation
(``harvester evaluate --out DIR`` writes ``DIR/index.html``).

The page holds the success-rate chart (Fig. 12, each rate with its 95 % Wilson interval),
Table 1 (obstacles and manipulation time of failure and success cases), Table 2 (failure
reasons by stage, their share and the paper's category), the failures grouped by stage and
reason, and one card per attempt: its outcome, the camera frame at alignment with the
target and its occupied RoI blocks drawn over it (:class:`harvester.records.AttemptImage`)
and its planned path (:func:`harvester.app.plot.attempt_png`), each linking to a larger
view. The figures are those :func:`harvester.app.report.compute` (a database) or
:func:`harvester.app.evaluation.harvest.aggregate` (an evaluation) made; nothing is counted
here again.

The page needs nothing else: the CSS is inline, the pictures are ``data:`` URIs, there is
no script, and the larger views are in-page ``:target`` overlays. An evaluation's larger
views are files beside it instead (``attempts/``, linked relatively), to keep the page
small. Every string from the records is escaped.
"""

from __future__ import annotations

import base64
import html
import json
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from harvester.app.report import STAGE_TITLES, STAGES, paper_category
from harvester.app.stats import interval_text
from harvester.records import AttemptImage, AttemptRecord
from harvester.stages import FAILURE_STAGES

THUMB_WIDTH = 240
ALL = (*STAGES, "whole")

_CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:0;color:#222;background:#fafafa}
header,main{max-width:1180px;margin:0 auto;padding:0 16px}
h1{font-size:22px;margin:16px 0 4px}h2{font-size:18px;margin:24px 0 8px}
h3{font-size:15px;margin:16px 0 6px}nav a{margin-right:12px}
.meta{color:#555;margin:0 0 8px}
table{border-collapse:collapse;background:#fff;margin:4px 0 8px}
th,td{border:1px solid #ccc;padding:3px 8px;text-align:right}
th:first-child,td:first-child,td.l{text-align:left}
tr.stage th{background:#eef1f5;text-align:left}
.overview{display:grid;grid-template-columns:repeat(auto-fit,minmax(560px,1fr));gap:0 24px}
.overview.wide{grid-template-columns:1fr}
.chart{margin:0}.chart img{max-width:100%;height:auto;background:#fff;border:1px solid #ddd}
.cards{display:grid;grid-template-columns:repeat(auto-fill,minmax(520px,1fr));gap:10px}
.card{background:#fff;border:1px solid #ccc;border-left:5px solid #6a9f58;padding:6px 10px}
.card.failure{border-left-color:#c0504d}
.card h4{margin:2px 0;font-size:14px}.card p{margin:2px 0}
.pics{display:flex;gap:8px;margin:6px 0}
.pics img{width:240px;height:auto;display:block;border:1px solid #ddd}
.placeholder{width:240px;height:135px;display:flex;align-items:center;justify-content:center;
 background:#eee;color:#777;border:1px dashed #bbb}
.detail{font:12px monospace;color:#555;word-break:break-all}
.box{display:none}
.box:target{display:flex;position:fixed;inset:0;background:rgba(0,0,0,.82);
 align-items:center;justify-content:center;z-index:9}
.box figure{margin:0;max-width:96vw;max-height:96vh;text-align:center;color:#fff}
.box img{max-width:94vw;max-height:88vh;background:#fff}
.box a{color:#fff}
.shut{position:fixed;inset:0}
.box figure{position:relative}
"""


def esc(value: Any) -> str:
    """``value`` as text, HTML-escaped (quotes too)."""
    return html.escape(str(value), quote=True)


def data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _mime(data: bytes) -> str:
    return "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"


def thumbnail(png_or_jpeg: bytes, width: int = THUMB_WIDTH) -> bytes:
    """A JPEG thumbnail ``width`` pixels wide of a PNG or JPEG picture."""
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(png_or_jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a PNG or JPEG picture")
    h, w = img.shape[:2]
    if w > width:
        img = cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return buf.tobytes()


# --------------------------------------------------------------------------------------
# What a page shows
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Card:
    """One attempt on the page. ``plot`` is the path plot (PNG); ``image_href`` and
    ``plot_href`` link the larger views (``None``: embedded in the page)."""

    key: str  # the anchor: letters, digits, - and _
    title: str
    outcome: str
    stage: str | None = None
    reason: str | None = None
    time_s: float | None = None
    obstacles: Mapping[str, int] = field(default_factory=dict)
    detail: str | None = None
    image: AttemptImage | None = None
    plot: bytes | None = None
    image_href: str | None = None
    plot_href: str | None = None


@dataclass(frozen=True)
class Column:
    """One set of figures (a harvest, or one policy of an evaluation): ``rep`` is shaped
    as :func:`harvester.app.report.compute` makes it; ``paper`` the paper's field rates in
    percent per stage, where given."""

    name: str
    rep: Mapping[str, Any]
    cards: Sequence[Card]
    paper: Mapping[str, float | None] | None = None


def anchor(*parts: Any) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", "-".join(str(p) for p in parts))


def record_card(record: AttemptRecord, image: AttemptImage | None, key: str, title: str,
                plot: bytes | None = None) -> Card:
    """The card of one attempt record (``plot``: its path plot, drawn elsewhere)."""
    from harvester.app.report import stage_obstacles

    failed = record.stages.get(record.failure_stage or "")
    detail = None if failed is None or not failed.detail else json.dumps(failed.detail)
    return Card(
        key=key,
        title=title,
        outcome=record.outcome.value,
        stage=record.failure_stage,
        reason=record.failure_reason,
        time_s=record.manipulation_time_s,
        obstacles=stage_obstacles(record),
        detail=None if detail is None else detail[:300],
        image=image,
        plot=plot,
    )


def graded_card(card: Card, graded: Any) -> Card:
    """An evaluation's card shows the attempt as graded (``AttemptResult``, from the ground
    truth: :mod:`harvester.app.evaluation.grading`); where that differs from the record,
    the detail says what the controller recorded."""
    outcome = "success" if graded.success else "failure"
    if (outcome, graded.failure_stage, graded.failure_reason) == (
            card.outcome, card.stage, card.reason):
        return card
    said = f"the controller recorded {card.outcome}"
    if card.reason:
        said += f" ({card.stage}: {card.reason})"
    detail = said if not card.detail else f"{said}; {card.detail}"
    return replace(card, outcome=outcome, stage=graded.failure_stage,
                   reason=graded.failure_reason, detail=detail[:300])


def path_plot(record: AttemptRecord) -> bytes | None:
    """The attempt's path plot as PNG, or ``None`` when there is nothing to draw."""
    from harvester.app.plot import PlotError, attempt_png

    try:
        return attempt_png(record)
    except PlotError:
        return None


# --------------------------------------------------------------------------------------
# The page
# --------------------------------------------------------------------------------------


def _head(columns: Sequence[Column], first: str, per: Sequence[str]) -> str:
    many = len(columns) > 1
    row1 = f"<tr><th rowspan='{2 if many else 1}'>{esc(first)}</th>"
    if not many:
        return row1 + "".join(f"<th>{esc(h)}</th>" for h in per) + "</tr>"
    row1 += "".join(f"<th colspan='{len(per)}'>{esc(c.name)}</th>" for c in columns) + "</tr>"
    return row1 + "<tr>" + "".join(f"<th>{esc(h)}</th>" for _ in columns for h in per) + "</tr>"


def _num(value: float | None, unit: str = "") -> str:
    return "-" if value is None else f"{value:.1f}{unit}"


def _rates_table(columns: Sequence[Column]) -> str:
    paper = any(c.paper for c in columns)
    per = ["successes / attempts", "rate", "95 % interval"] + (["paper (field)"] if paper else [])
    rows = [_head(columns, "stage", per)]
    for stage in ALL:
        cells = []
        for c in columns:
            s = c.rep["success_rates"][stage]
            cells += [f"{s['successes']} / {s['attempts']}",
                      "-" if s["rate"] is None else f"{100 * s['rate']:.1f} %",
                      interval_text(s["successes"], s["attempts"])]
            if paper:
                field_rate = (c.paper or {}).get(stage)
                cells.append("-" if field_rate is None else f"{field_rate:.1f} %")
        rows.append(f"<tr><td>{esc(STAGE_TITLES[stage])}</td>"
                    + "".join(f"<td>{esc(x)}</td>" for x in cells) + "</tr>")
    return "<table id='rates-table'>" + "".join(rows) + "</table>"


def _table1(columns: Sequence[Column]) -> str:
    rows = [_head(columns, "average", ["failure cases", "success cases"])]
    for stage in ALL:
        cells = [_num(c.rep["mean_obstacles"][stage][case])
                 for c in columns for case in ("failure", "success")]
        rows.append(f"<tr><td>obstacles, {esc(STAGE_TITLES[stage])}</td>"
                    + "".join(f"<td>{x}</td>" for x in cells) + "</tr>")
    cells = [_num(c.rep["mean_manipulation_time_s"][case], " s")
             for c in columns for case in ("failure", "success")]
    rows.append("<tr><td>manipulation time</td>"
                + "".join(f"<td>{x}</td>" for x in cells) + "</tr>")
    return "<table id='table1'>" + "".join(rows) + "</table>"


def _table2(columns: Sequence[Column]) -> str:
    width = 1 + 2 * len(columns)
    rows = ["<tr><th>stage / failure reason</th><th>paper category</th>"
            + "".join(f"<th>{esc(c.name + ': ' if c.name else '')}count</th>"
                      f"<th>{esc(c.name + ': ' if c.name else '')}share</th>" for c in columns)
            + "</tr>"]
    any_failure = False
    for stage in FAILURE_STAGES:
        tables = [c.rep["failure_reasons"][stage] for c in columns]
        if not any(t["failures"] for t in tables):
            continue
        any_failure = True
        totals = ", ".join(f"{esc(c.name) + ' ' if c.name else ''}{t['failures']}"
                           for c, t in zip(columns, tables, strict=True))
        plural = "failure" if sum(t["failures"] for t in tables) == 1 else "failures"
        rows.append(f"<tr class='stage'><th colspan='{width + 1}'>{esc(STAGE_TITLES[stage])}"
                    f" ({totals} {plural})</th></tr>")
        names = list(dict.fromkeys(n for t in tables for n in t["reasons"]))
        for name in names:
            got = [t["reasons"].get(name) for t in tables]
            category = next((g["paper_category"] for g in got if g), None)
            cells = "".join("<td>0</td><td>-</td>" if g is None else
                            f"<td>{g['count']}</td><td>{100 * g['share']:.1f} %</td>"
                            for g in got)
            rows.append(f"<tr><td class='l'><a href='#fail-{anchor(stage, name)}'>"
                        f"{esc(name)}</a></td><td class='l'>{esc(category or '-')}</td>"
                        f"{cells}</tr>")
    if not any_failure:
        rows.append(f"<tr><td colspan='{width + 1}'>no failures</td></tr>")
    return "<table id='table2'>" + "".join(rows) + "</table>"


def _failures(columns: Sequence[Column]) -> str:
    groups: dict[tuple[str, str], list[tuple[Column, Card]]] = {}
    for c in columns:
        for card in c.cards:
            if card.outcome == "failure":
                key = (card.stage or "whole", card.reason or "unknown")
                groups.setdefault(key, []).append((c, card))
    if not groups:
        return "<p>No failures.</p>"
    out = []
    order = {s: i for i, s in enumerate(FAILURE_STAGES)}
    for (stage, reason), items in sorted(groups.items(),
                                         key=lambda kv: (order.get(kv[0][0], 99), kv[0][1])):
        links = ", ".join(
            f"<a href='#{card.key}'>{esc((c.name + ' ') if c.name else '')}{esc(card.title)}</a>"
            for c, card in items)
        title = STAGE_TITLES.get(stage, stage)
        out.append(f"<li id='fail-{anchor(stage, reason)}'><b>{esc(title)}: {esc(reason)}</b>"
                   f" ({len(items)}): {links}</li>")
    return "<ul class='failures'>" + "".join(out) + "</ul>"


def _picture(card: Card, what: str, thumb: bytes | None, full: bytes | None,
             href: str | None, boxes: list[str]) -> str:
    name = "camera frame at alignment" if what == "cam" else "planned path"
    if thumb is None:
        return f"<div class='placeholder'>no {name}</div>"
    alt = esc(f"{card.title}: {name}")
    img = f"<img class='thumb' src='{data_uri(thumb, _mime(thumb))}' alt='{alt}'>"
    if href is None and full is not None:
        href = f"#{card.key}-{what}"
        boxes.append(
            f"<div class='box' id='{card.key}-{what}'><a class='shut' href='#{card.key}'"
            f" aria-label='close'></a><figure><img src='{data_uri(full, _mime(full))}'"
            f" alt='{alt}'><figcaption>{alt} <a href='#{card.key}'>close</a></figcaption>"
            "</figure></div>")
    return img if href is None else f"<a href='{esc(href)}' title='larger view'>{img}</a>"


def _card(card: Card, boxes: list[str]) -> str:
    facts = [esc(card.outcome)]
    if card.outcome == "failure":
        stage = card.stage or "whole"
        category = paper_category(card.reason or "")
        where = ("" if stage == "before" else "in ") + STAGE_TITLES.get(stage, stage)
        facts = [f"failure {esc(where)}: <b>{esc(card.reason or 'unknown')}</b>"
                 + (f" [paper {esc(category)}]" if category else "")]
    if card.time_s is not None:
        facts.append(f"{card.time_s:.1f} s")
    if card.obstacles:
        facts.append("obstacles " + ", ".join(f"{esc(s)} {esc(n)}"
                                              for s, n in card.obstacles.items()))
    cam = _picture(card, "cam", None if card.image is None else card.image.thumb,
                   None if card.image is None else card.image.jpeg, card.image_href, boxes)
    plot = _picture(card, "plot", None if card.plot is None else thumbnail(card.plot),
                    card.plot, card.plot_href, boxes)
    detail = f"<p class='detail'>{esc(card.detail)}</p>" if card.detail else ""
    return (f"<article class='card {esc(card.outcome)}' id='{card.key}'>"
            f"<h4>{esc(card.title)}</h4><p>{' · '.join(facts)}</p>"
            f"<div class='pics'>{cam}{plot}</div>{detail}</article>")


def page(title: str, summary: Sequence[str], columns: Sequence[Column], chart: bytes) -> str:
    """The whole page (HTML5, one string, ASCII: other characters as references)."""
    boxes: list[str] = []
    attempts = []
    for c in columns:
        cards = "".join(_card(card, boxes) for card in c.cards) or "<p>No attempts.</p>"
        heading = f"<h3>{esc(c.name)} ({len(c.cards)} attempts)</h3>" if c.name else ""
        attempts.append(f"{heading}<div class='cards'>{cards}</div>")
    body = [
        f"<header><h1>{esc(title)}</h1>",
        "".join(f"<p class='meta'>{esc(line)}</p>" for line in summary),
        "<nav><a href='#rates'>Success rates</a><a href='#table1-section'>Table 1</a>"
        "<a href='#table2-section'>Table 2</a><a href='#failures'>Failures</a>"
        "<a href='#attempts'>Attempts</a></nav></header><main>",
        f"<div class='overview{' wide' if len(columns) > 1 else ''}'>",
        "<section id='rates'><h2>Success rates (Fig. 12)</h2><p>A stage counts the attempts "
        "with obstacles in it that reached it; the whole process counts every finished "
        "attempt. Error bars "
        "and intervals: 95 % Wilson score intervals; n: the attempts a bar stands on.</p>"
        f"<figure class='chart'><img id='chart' src='{data_uri(chart, 'image/png')}' "
        "alt='success rates per stage with 95 % intervals'></figure>",
        _rates_table(columns), "</section><div>",
        "<section id='table1-section'><h2>Average number of obstacles and manipulation time "
        "(Table 1)</h2>", _table1(columns), "</section>",
        "<section id='table2-section'><h2>Failure reasons by stage (Table 2)</h2>",
        _table2(columns), "</section></div></div>",
        "<section id='failures'><h2>Failures by stage and reason</h2>", _failures(columns),
        "</section>",
        "<section id='attempts'><h2>Attempts</h2>", *attempts, "</section></main>",
        *boxes,
    ]
    text = (f"<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            "<meta name='viewport' content='width=device-width, initial-scale=1'>"
            f"<title>{esc(title)}</title><style>{_CSS}</style></head><body>"
            + "\n".join(body) + "\n</body></html>\n")
    return text.encode("ascii", "xmlcharrefreplace").decode("ascii")


def _write(path: Path, text: str, option: str) -> Path:
    from harvester.app.cli.options import write_text

    return write_text(path, text, option)


def _write_bytes(path: Path, data: bytes) -> str:
    """Write a larger view beside the page; its link relative to the page's folder."""
    from harvester.errors import DataError

    try:
        path.write_bytes(data)
    except OSError as exc:
        raise DataError(f"{path}: cannot write the picture: {exc.strerror or exc}") from None
    return f"{path.parent.name}/{path.name}"


# --------------------------------------------------------------------------------------
# A harvest (the database) and an evaluation
# --------------------------------------------------------------------------------------


def report_page(rep: Mapping[str, Any], records: Sequence[AttemptRecord],
                images: Mapping[int, AttemptImage | None], title: str,
                plot: Callable[[AttemptRecord], bytes | None] = path_plot) -> str:
    """The page of :func:`harvester.app.report.compute`'s ``rep`` for ``records``, with
    their pictures (``images`` by attempt id; a missing one shows a placeholder)."""
    from harvester.app.charts import png_bytes
    from harvester.app.report import draw_success_rates

    cards = [record_card(r, images.get(r.id), anchor(f"a{r.id}"),
                         f"attempt {r.id} (run {r.run_id})", plot(r)) for r in records]
    extra = [f"{rep[k]} {k.replace('_', ' ')}" for k in ("interrupted", "in_progress") if rep[k]]
    runs = "run" if rep["runs"] == 1 else "runs"
    summary = [f"{rep['attempts']} finished attempts in {rep['runs']} {runs}"
               + (f" ({', '.join(extra)}: not counted)" if extra else "")]
    chart = png_bytes(lambda p: draw_success_rates(rep, p))
    return page(title, summary, [Column("", rep, cards)], chart)


def write_report(db: str | Path, records: Sequence[AttemptRecord], rep: Mapping[str, Any],
                 out: Path) -> Path:
    """``harvester report --html``: the page of ``db``'s ``records`` (read-only) to
    ``out``."""
    from harvester.records import AttemptStore

    with AttemptStore(db, readonly=True) as store:
        images = {r.id: store.image(r.id) for r in records}
    return _write(out, report_page(rep, records, images, f"harvest report: {db}"), "--html")


def figures_as_report(fig: Mapping[str, Any]) -> dict[str, Any]:
    """An evaluation's figures (:func:`~harvester.app.evaluation.harvest.aggregate`) in the
    layout of :func:`harvester.app.report.compute`, for the same tables."""
    rates = {s: {"successes": fig["stages"][s]["successes"],
                 "attempts": fig["stages"][s]["attempts"],
                 "rate": fig["stages"][s]["success_rate"]} for s in STAGES}
    rates["whole"] = {"successes": fig["successes"], "attempts": fig["attempts"],
                      "rate": fig["success_rate"] if fig["attempts"] else None}
    reasons = {}
    for stage in FAILURE_STAGES:
        counts = fig["failure_reasons"].get(stage, {})
        total = sum(counts.values())
        reasons[stage] = {"failures": total, "reasons": {
            name: {"count": n, "share": n / total, "paper_category": paper_category(name)}
            for name, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))}}
    return {
        "attempts": fig["attempts"],
        "successes": fig["successes"],
        "success_rates": rates,
        "mean_obstacles": {s: {case: fig["mean_obstacles"][case][s]
                               for case in ("failure", "success")} for s in ALL},
        "mean_manipulation_time_s": fig["mean_manipulation_time_s"],
        "failure_reasons": reasons,
    }


def write_evaluation(out: Path, cultivar: str, seeds: Sequence[int],
                     figures: Mapping[str, Mapping[str, Any]],
                     attempts: Mapping[str, Sequence[Any]], workers: int = 1) -> Path:
    """``DIR/index.html`` of an evaluation: the policies side by side, with the pictures
    the workers collected (``AttemptResult.record`` and ``.image``): thumbnails in the
    page, the larger views in ``DIR/attempts/`` (camera frames as JPEG, path plots as
    PNG). The path plots are drawn on ``workers`` processes."""
    from concurrent.futures import ProcessPoolExecutor

    from harvester.app.charts import png_bytes
    from harvester.app.evaluation.grading import GRADING_TEXT
    from harvester.app.evaluation.harvest import PAPER_FIGURES, draw_comparison

    folder = out / "attempts"
    folder.mkdir(exist_ok=True)
    rows = [(p, a) for p, rs in attempts.items() for a in rs]
    records = [a.record for _, a in rows if a.record is not None]
    if workers > 1 and len(records) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            drawn = list(pool.map(path_plot, records, chunksize=4))
    else:
        drawn = [path_plot(r) for r in records]
    plots = iter(drawn)
    cards: dict[str, list[Card]] = {p: [] for p in attempts}
    for policy, a in rows:
        if a.record is None:
            continue
        key = anchor(policy, f"s{a.seed}", f"a{a.record.id}")
        plot = next(plots)
        card = graded_card(record_card(a.record, a.image, key,
                                       f"seed {a.seed}, attempt {a.record.id}", plot), a)
        links = {}
        if a.image is not None:
            links["image_href"] = _write_bytes(folder / f"{key}-cam.jpg", a.image.jpeg)
        if plot is not None:
            links["plot_href"] = _write_bytes(folder / f"{key}-plot.png", plot)
        cards[policy].append(replace(card, **links))
    paper = PAPER_FIGURES.get(cultivar, {})
    columns = [Column(p, figures_as_report(figures[p]), cards[p], paper.get(p))
               for p in attempts]
    chart = png_bytes(lambda path: draw_comparison(cultivar, dict(figures), path))
    from sim_drivers.version import describe

    sim = describe()
    summary = [f"Simulated harvest of {len(seeds)} seeded {cultivar} scenes (seeds "
               f"{seeds[0]}..{seeds[-1]}; simulator version {sim['version']}, parameters "
               f"{sim['digest']}; {GRADING_TEXT}). Simulation results; the paper's "
               "figures are field results (Xiong, Ge, From 2020, sec. 3.3)."]
    text = page(f"harvester evaluate: {cultivar}", summary, columns, chart)
    return _write(out / "index.html", text, "--out")
