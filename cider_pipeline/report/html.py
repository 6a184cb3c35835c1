"""The report as one self-contained HTML page: inline CSS, images embedded as base64 JPEG.

Nothing is fetched when it opens (no scripts, fonts, style sheets or images from elsewhere),
so it reads the same offline, mailed, or copied out of the workspace.  Every name from the
workspace is escaped.  A section whose stage has not run says so.
"""
from __future__ import annotations

import base64
import datetime
import html
import json

import cv2
import numpy as np

from .. import __version__
from .collect import Facts, StageFacts, ViewFacts

JPEG_QUALITY = 80

CSS = """
body{font:14px/1.45 system-ui,-apple-system,'Segoe UI',sans-serif;margin:0 auto;max-width:1200px;
padding:0 16px 48px;color:#222;background:#fff}
h1{font-size:22px;margin:20px 0 4px}h2{font-size:18px;margin:28px 0 8px;border-bottom:1px solid #ddd}
.muted{color:#777}.warn{background:#fff4e0;border:1px solid #f0c070;padding:8px 12px;border-radius:4px}
.warn li{margin:2px 0}table{border-collapse:collapse;margin:6px 0}
td,th{border:1px solid #ddd;padding:3px 7px;text-align:left;vertical-align:top}th{background:#f4f4f4}
td.n{text-align:right;font-variant-numeric:tabular-nums}img{display:block;max-width:100%}
.pics{display:flex;flex-wrap:wrap;gap:12px}.pics figure{margin:0}figcaption{font-size:12px;color:#555}
.bar{background:#6a8fd0;height:10px;display:inline-block}pre{background:#f7f7f7;padding:6px;margin:0;
font-size:12px;white-space:pre-wrap}.views td img{height:135px;width:auto}
"""


def data_uri(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> str:
    """A ``data:image/jpeg;base64,...`` URI of an RGB uint8 image."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("cannot encode a JPEG thumbnail")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def page(facts: Facts, pictures: dict) -> str:
    """The whole page.  ``pictures``: ``top`` (data URI or None), ``renders`` and ``mesh``
    (lists of (caption, data URI)), ``views`` ({view index: {photo, depth, conf: data URI}})."""
    parts = [header(facts), warnings(facts), inputs(facts), sfm(facts, pictures.get("top")),
             views(facts, pictures.get("views", {})), fusion(facts, pictures.get("renders", [])),
             mesh(facts, pictures.get("mesh", [])), stages(facts.stages)]
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>cider report: {esc(facts.root.name)}</title><style>{CSS}</style></head><body>\n"
            + "\n".join(parts) + "\n</body></html>\n")


def esc(x) -> str:
    return html.escape(str(x), quote=True)


def num(x, fmt="{:,}") -> str:
    return "-" if x is None else fmt.format(x)


def header(f: Facts) -> str:
    now = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    regs = len(f.sfm["registered"]) if f.sfm else None
    line = [f"{len(f.views)} views"]
    if f.inputs:
        line.insert(0, f"{num(f.inputs['found'])} photos found")
    if regs is not None:
        line.append(f"{regs} registered")
    if f.depth:
        line.append(f"{len(f.depth['done'])} depth maps")
    if f.fusion:
        line.append(f"{f.fusion['points']:,} points fused")
    return (f"<h1>cider report: {esc(f.root.name)}</h1>"
            f"<p class=\"muted\">{esc(f.root.resolve())} &middot; written {esc(now)} by cider {esc(__version__)}</p>"
            f"<p><b>{esc(', '.join(line))}</b></p>")


def warnings(f: Facts) -> str:
    if not f.warnings:
        return "<h2>Warnings</h2><p>None: no photo, view or stage was left out.</p>"
    items = "".join(f"<li>{esc(w)}</li>" for w in f.warnings)
    return f"<h2>Warnings</h2><div class=\"warn\"><ul>{items}</ul></div>"


def not_run(stage: str, command: str) -> str:
    return f"<p class=\"muted\">{esc(stage)} has not run on this workspace (<code>{esc(command)}</code>).</p>"


def inputs(f: Facts) -> str:
    out = ["<h2>Inputs</h2>"]
    i = f.inputs
    if i is None:
        out.append("<p class=\"muted\">No SfM record (records/sfm.json): the workspace was not made by "
                   f"<code>cider sfm</code>; it has {len(f.views)} views.</p>")
        return "".join(out)
    out.append(f"<p>{num(i['found'])} photos found in {esc(i.get('image_dir'))}"
               + (f" (known cameras: {esc(i['cameras_from'])})" if i.get("cameras_from") else "")
               + (f" (COLMAP model imported from {esc(i['from_colmap'])})" if i.get("from_colmap") else "")
               + f", {num(i['used'])} used, {len(i['skipped'])} skipped.</p>")
    if i["skipped"]:
        rows = "".join(f"<tr><td>{esc(s.get('name'))}</td><td>{esc(s.get('reason'))}</td></tr>" for s in i["skipped"])
        out.append(f"<table><tr><th>skipped photo</th><th>why</th></tr>{rows}</table>")
    return "".join(out)


def sfm(f: Facts, top: str | None) -> str:
    out = ["<h2>Structure from motion</h2>"]
    s = f.sfm
    if s is None:
        return "".join(out) + not_run("SfM", "cider sfm PHOTOS OUT")
    err = s["mean_reprojection_error"]
    out.append(f"<p>{len(s['registered'])} images registered, {len(s['unregistered'])} not registered; "
               f"{s['points']:,} points, mean track length {num(s['track_length_mean'], '{:.2f}')} images, "
               f"mean reprojection error {num(err, '{:.3f}')} px.</p>")
    out.append(f"<p><b>Registered:</b> {esc(', '.join(s['registered']))}</p>")
    if s["unregistered"]:
        out.append(f"<p><b>Not registered:</b> {esc(', '.join(s['unregistered']))}</p>")
    if s["track_lengths"]:
        out.append(histogram("track length (images)", "points", s["track_lengths"]))
    if top:
        out.append(figure(top, "From above: the cameras (red, a line along the viewing direction) "
                               "and the sparse points"))
    return "".join(out)


def histogram(key: str, value: str, counts: dict) -> str:
    top = max(counts.values()) or 1
    rows = "".join(f"<tr><td class=\"n\">{k}</td><td class=\"n\">{n:,}</td>"
                   f"<td><span class=\"bar\" style=\"width:{max(1, round(200 * n / top))}px\"></span></td></tr>"
                   for k, n in counts.items())
    return f"<table><tr><th>{esc(key)}</th><th>{esc(value)}</th><th></th></tr>{rows}</table>"


def figure(uri: str, caption: str) -> str:
    return f"<figure><img src=\"{uri}\" alt=\"{esc(caption)}\"><figcaption>{esc(caption)}</figcaption></figure>"


def views(f: Facts, pics: dict) -> str:
    out = [f"<h2>Views ({len(f.views)})</h2>"]
    if f.depth is None:
        out.append(not_run("Depth", "cider depth OUT"))
    head = ("<tr><th>view</th><th>photo</th><th>depth</th><th>confidence</th>"
            f"<th>confident (&ge; {f.confident_threshold:g})</th><th>sources used</th><th>fused</th></tr>")
    rows = [view_row(v, pics.get(v.index, {})) for v in f.views]
    out.append(f"<table class=\"views\">{head}{''.join(rows)}</table>")
    return "".join(out)


def view_row(v: ViewFacts, pics: dict) -> str:
    def cell(key):
        return f"<td><img src=\"{pics[key]}\" alt=\"{key} of {esc(v.name)}\"></td>" if pics.get(key) else \
            "<td class=\"muted\">-</td>"

    size = f"<br><span class=\"muted\">{v.depth_size[0]}x{v.depth_size[1]}</span>" if v.depth_size else ""
    share = num(None if v.confident is None else 100 * v.confident, "{:.1f} %")
    fused = (f"{v.fused.get('fused', 0):,} new points of {v.fused.get('candidates', 0):,} candidates"
             if v.fused else "-")
    return (f"<tr><td>{v.index}<br>{esc(v.name)}</td>{cell('photo')}{cell('depth')}{cell('conf')}"
            f"<td class=\"n\">{share}{size}</td><td>{esc(', '.join(v.sources)) or '-'}</td><td>{fused}</td></tr>")


def fusion(f: Facts, renders: list) -> str:
    out = ["<h2>Fusion</h2>"]
    if f.fusion is None:
        return "".join(out) + not_run("Fusion", "cider fuse OUT")
    u = f.fusion
    out.append(f"<p>{u['points']:,} points from {num(u['views'])} views in {esc(u['output'])}.</p>")
    if u["views_histogram"]:
        out.append(histogram("consistent views", "points", u["views_histogram"]))
    if renders:
        out.append("<div class=\"pics\">" + "".join(figure(uri, cap) for cap, uri in renders) + "</div>")
    return "".join(out)


def mesh(f: Facts, renders: list) -> str:
    if f.mesh is None:
        return ""
    triangles = f", {f.mesh_triangles:,} triangles" if isinstance(f.mesh_triangles, int) else ""
    drawn = "" if f.mesh_faces is not None else " (drawn as points: its faces could not be read)"
    out = [f"<h2>Mesh</h2><p>mesh.ply: {len(f.mesh[0]):,} vertices{triangles}{drawn}.</p>"]
    if renders:
        out.append("<div class=\"pics\">" + "".join(figure(uri, cap) for cap, uri in renders) + "</div>")
    return "".join(out)


def stages(stages_: list[StageFacts]) -> str:
    out = ["<h2>Stages</h2>"]
    if not stages_:
        return "".join(out) + "<p class=\"muted\">No stage records (records/*.json).</p>"
    rows = []
    for s in stages_:
        steps = ", ".join(f"{k} {v:.1f} s" for k, v in s.times.items())
        settings = json.dumps(s.settings, indent=1, sort_keys=True, default=str)
        start = f"<br><span class=\"muted\">from {num(s.start_mib, '{:,.0f} MiB')}</span>" if s.start_mib else ""
        rows.append(f"<tr><td>{esc(s.name)}</td><td class=\"n\">{num(s.seconds, '{:.1f} s')}</td>"
                    f"<td class=\"n\">{num(s.peak_mib, '{:,.0f} MiB')}{start}</td>"
                    f"<td>{esc(steps) or '-'}</td><td><pre>{esc(settings)}</pre></td></tr>")
    return (f"{''.join(out)}<table><tr><th>stage</th><th>time</th><th>peak memory</th><th>steps</th>"
            f"<th>settings</th></tr>{''.join(rows)}</table>"
            "<p class=\"muted\">Time and peak memory of the run that made each stage's result: the process's "
            "peak resident memory while the stage ran (and, below it, what the process held when the stage "
            "started: a pipeline runs its stages in one process). The report's own row is this page's run up to "
            "its writing. '-': the record does not keep it.</p>")
