"""Self-contained HTML pages: a calibration report and a Monte Carlo study summary.

A report travels: it is mailed to a colleague, attached to a ticket, opened on a shop-floor
machine without a network. So each page is one file that needs nothing else: plots are inline
SVG drawn by matplotlib (no pyplot, so no global state and no GUI backend), the style sheet
and the few lines of script (sortable tables) are in the page, there is no URL of any kind,
and the fonts are the reader's own. The report itself rides along in a
``<script type="application/json" id="report-data">`` block and every number cell carries its
exact value in ``data-value``, so a machine (or a test) can compare the page with the JSON.

Only the keys of INTERFACE.md section 5 are required; every other section renders from what
the report has and says "not in this report" otherwise, so pages of older or newer reports
still open.
"""

from __future__ import annotations

import hashlib
import html
import io
import json
import math
import re
from collections.abc import Iterable

import numpy as np

REQUIRED_KEYS = (
    "method",
    "solver",
    "status",
    "iterations",
    "rms_before",
    "rms_after",
    "identified",
    "non_identifiable",
    "planes",
)

# Keys the calibration page shows in a section of its own; the others are listed at the end.
_SHOWN_KEYS = set(REQUIRED_KEYS) | {
    "message",
    "sigma",
    "n_rows",
    "n_configs",
    "rank",
    "condition_number",
    "units",
    "regrouping",
    "loss",
    "downweighted",
    "data_excitation",
    "flagged",
    "implausible",
    "robot",
    "data",
    "command",
    "version",
    "holdout",
    "noise",
    "noise_estimated",
    "prior",
    "correlation",
    "residuals",
}

# Parameters whose change is marked as one of the largest, in units of their std.
_TOP_MOVERS = 5
# Group plots by (method, tool) only when label groups (planes, points) are more than this.
_MAX_PLOT_GROUPS = 8
# Scatter plots with more markers than this are rasterised inside the SVG (page size).
_RASTER_ABOVE = 2000

_NOT_IN_REPORT = "not in this report"


# ----------------------------------------------------------------------------- numbers


def _finite(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _exact(value) -> str:
    """The value as the JSON writes it, for ``data-value`` attributes."""
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    return str(value)


def _fmt(value, digits: int = 7) -> str:
    """A number for reading: ``digits`` significant digits, '-' for missing."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "NaN"
        if math.isinf(value):
            return "∞" if value > 0 else "−∞"
        return format(value, f".{digits}g").replace("-", "−")
    return str(value)


def _length_unit(magnitude: float) -> tuple[str, float]:
    """A length unit (name, metres per unit) that writes ``magnitude`` m with 1-3 digits
    before the point."""
    if not _finite(magnitude) or magnitude == 0:
        return "mm", 1e-3
    for name, scale in (("m", 1.0), ("mm", 1e-3), ("µm", 1e-6)):
        if abs(magnitude) >= scale:
            return name, scale
    return "nm", 1e-9


def _length(value, digits: int = 6) -> str:
    if not _finite(value):
        return _fmt(value)
    name, scale = _length_unit(value)
    return f"{_fmt(value / scale, digits)} {name}"


_TOOL_SUFFIX = re.compile(r"^([a-z]+\d+)\.[A-Za-z0-9_-]+$")


def parameter_kind(name: str) -> str:
    """``angle``, ``length``, ``gain`` or ``coefficient`` (plane a, b, c, in 1/m), from the
    parameter names of INTERFACE.md sections 3, 7 and 9; ``other`` for a name it does not
    know, shown in the report's own units."""
    match = _TOOL_SUFFIX.match(name)
    if match and not name.startswith(("plane", "anchor", "base")):
        name = match.group(1)
    if re.fullmatch(r"plane\d+\.[abc]", name):
        return "coefficient"
    if re.fullmatch(r"plane\d+\.tilt\d", name) or name in (
        "base.roll",
        "base.pitch",
        "base.yaw",
    ):
        return "angle"
    if re.fullmatch(r"plane\d+\.offset", name) or re.fullmatch(
        r"(base|anchor)\.(x|y|z|offset)", name
    ):
        return "length"
    if re.fullmatch(r"(theta|alpha|beta|gamma)\d+", name):
        return "angle"
    if re.fullmatch(r"(d|r|b|x|y|z)\d+", name):
        return "length"
    if re.fullmatch(r"k\d+", name):
        return "gain"
    return "other"


# Display units of changes and standard deviations: (unit, report units per display unit).
_CHANGE_UNITS = {
    "angle": ("mrad", 1e-3),
    "length": ("mm", 1e-3),
    "gain": ("×10⁻³", 1e-3),
    "coefficient": ("1/m", 1.0),
    "other": ("", 1.0),
}
_SI_UNITS = {"angle": "rad", "length": "m", "gain": "", "coefficient": "1/m", "other": ""}


# ----------------------------------------------------------------------------- HTML bits


def _e(text) -> str:
    return html.escape(str(text), quote=True)


def _num_td(value, text: str | None = None, cls: str = "num", extra: str = "") -> str:
    """A number cell: the text for reading, the exact value in ``data-value``."""
    shown = _fmt(value) if text is None else text
    return f'<td class="{cls}" data-value="{_e(_exact(value))}"{extra}>{shown}</td>'


def _json_script(element_id: str, doc) -> str:
    """A JSON data block; ``<``, ``>`` and ``&`` are escaped so no text can close it."""
    text = json.dumps(_json_ready(doc), indent=1, allow_nan=False)
    text = text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
    return f'<script type="application/json" id="{element_id}">{text}</script>'


def _json_ready(value):
    """NaN and infinities become null (standard JSON), NumPy scalars Python numbers."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _not_in_report(what: str, why: str = "") -> str:
    tail = f" {why}" if why else ""
    return f'<p class="missing">{_e(what)}: {_NOT_IN_REPORT}.{_e(tail)}</p>'


def _section(anchor: str, title: str, body: str) -> str:
    return (
        f'<section id="{anchor}"><h2><a class="anchor" href="#{anchor}">#</a>{_e(title)}</h2>'
        f"{body}</section>"
    )


def _card(label: str, value_html: str, sub: str = "", key: str = "", value=None) -> str:
    attrs = f' data-key="{_e(key)}" data-value="{_e(_exact(value))}"' if key else ""
    sub_html = f'<div class="sub">{sub}</div>' if sub else ""
    return (
        f'<div class="card"{attrs}><div class="label">{_e(label)}</div>'
        f'<div class="value">{value_html}</div>{sub_html}</div>'
    )


def _status_class(status) -> str:
    if status == "converged":
        return "ok"
    if status in ("max_iterations", "stalled"):
        return "warn"
    return "bad"


# ----------------------------------------------------------------------------- plots


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    return fig


def _svg(fig, title: str) -> str:
    """The figure as inline SVG: no XML prolog, DTD, metadata or namespace URLs (HTML's
    parser needs none), and its ids prefixed so several plots can share one page."""
    import matplotlib

    buffer = io.StringIO()
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "jaxcal"}):
        fig.savefig(buffer, format="svg", metadata={"Date": None})
    text = buffer.getvalue()
    text = text[text.index("<svg") :]
    text = re.sub(r"<metadata>.*?</metadata>\s*", "", text, flags=re.S)
    text = re.sub(r'\s+xmlns(:\w+)?="[^"]*"', "", text)
    # A prefix from the content: deterministic pages, distinct ids across plots.
    prefix = "f" + hashlib.sha1(text.encode()).hexdigest()[:8] + "-"
    ids = set(re.findall(r'\sid="([^"]+)"', text))
    text = re.sub(r'(\sid=")([^"]+)"', lambda m: f'{m.group(1)}{prefix}{m.group(2)}"', text)
    text = re.sub(
        r'(href="#)([^"]+)"',
        lambda m: f'{m.group(1)}{prefix}{m.group(2)}"' if m.group(2) in ids else m.group(0),
        text,
    )
    text = re.sub(
        r"url\(#([^)]+)\)",
        lambda m: f"url(#{prefix}{m.group(1)})" if m.group(1) in ids else m.group(0),
        text,
    )
    text = text.replace("<svg", f'<svg role="img" aria-label="{_e(title)}"', 1)
    return f'<figure class="plot">{text}<figcaption>{_e(title)}</figcaption></figure>'


_COLOURS = ("#1f6feb", "#d1242f", "#2da44e", "#bf8700", "#8250df", "#0a7f8a", "#cf5a00", "#57606a")


def _colour(k: int, n: int):
    """Series colour k of n: the page's palette, or matplotlib's tab20 beyond 8 series."""
    if n <= len(_COLOURS):
        return _COLOURS[k]
    from matplotlib import colormaps

    return colormaps["tab20"](k % 20)


def _style_axes(ax) -> None:
    ax.grid(True, which="major", alpha=0.35, lw=0.6)
    ax.grid(True, which="minor", alpha=0.12, lw=0.4)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    ax.tick_params(labelsize=8)


# ----------------------------------------------------------------------------- residuals


def _residual_rows(residuals: dict) -> dict:
    """The residual lists checked (equal lengths) and ``method`` resolved to one per row."""
    if not isinstance(residuals, dict):
        raise ValueError("report key 'residuals' is not an object of lists")
    n = None
    out = {}
    for key in ("configuration", "before", "after"):
        values = residuals.get(key)
        if not isinstance(values, list):
            raise ValueError(f"report key 'residuals' has no list '{key}'")
        if n is None:
            n = len(values)
        elif len(values) != n:
            raise ValueError(
                f"report key 'residuals': '{key}' has {len(values)} entries, "
                f"'configuration' {n}; give one entry per configuration"
            )
        out[key] = values
    for key in ("term", "label", "tool", "orientation_before", "orientation_after"):
        values = residuals.get(key)
        if values is None:
            out[key] = [0 if key == "term" else None] * n
        elif not isinstance(values, list) or len(values) != n:
            raise ValueError(
                f"report key 'residuals': '{key}' is not a list of {n} entries "
                "(one per configuration)"
            )
        else:
            out[key] = values
    methods = residuals.get("method")
    if isinstance(methods, str):
        methods = [methods]
    if methods is None:
        out["method"] = [None] * n
    elif isinstance(methods, list) and len(methods) == n:
        out["method"] = methods
    elif isinstance(methods, list) and all(
        isinstance(t, int) and 0 <= t < len(methods) for t in out["term"]
    ):
        out["method"] = [methods[t] for t in out["term"]]
    else:
        raise ValueError(
            "report key 'residuals': 'method' gives neither one method per configuration "
            "nor one per term index"
        )
    out["n"] = n
    return out


def _group_name(method, tool, label) -> str:
    parts = []
    if method:
        parts.append(str(method))
    if label is not None:
        kind = "plane" if method and "plane" in str(method) else "point"
        if method and "plane" not in str(method) and "point" not in str(method):
            kind = "label"
        parts.append(f"{kind} {label}")
    if tool is not None:
        parts.append(f"tool {tool}")
    return " · ".join(parts) or "all"


def _groups(rows: dict, with_label: bool) -> dict[str, list[int]]:
    groups: dict[str, list[int]] = {}
    for i in range(rows["n"]):
        label = rows["label"][i] if with_label else None
        name = _group_name(rows["method"][i], rows["tool"][i], label)
        groups.setdefault(name, []).append(i)
    return groups


def _residual_section(report: dict, notes: Iterable[str]) -> str:
    residuals = report.get("residuals")
    notes_html = "".join(f'<p class="note">{_e(n)}</p>' for n in notes)
    if residuals is None and notes:
        return notes_html
    if residuals is None:
        return _not_in_report(
            "Per-configuration residuals",
            "Reports written by this version of 'jaxcal calibrate' carry them "
            "(report key 'residuals').",
        )
    rows = _residual_rows(residuals)
    if rows["n"] == 0:
        return notes_html + "<p>The report's residual lists are empty.</p>"
    by_label = _groups(rows, with_label=True)
    plot_groups = by_label if len(by_label) <= _MAX_PLOT_GROUPS else _groups(rows, False)
    parts = [notes_html]
    parts.append(_residual_scatter(rows, plot_groups, report))
    parts.append(_residual_histogram(rows, plot_groups))
    if any(v is not None for v in rows["orientation_after"]):
        parts.append(_orientation_scatter(rows, plot_groups))
    parts.append(_residual_table(rows, by_label))
    return "".join(parts)


def _floats(values) -> np.ndarray:
    return np.array([v if _finite(v) else np.nan for v in values], dtype=float)


def _residual_scatter(rows: dict, groups: dict, report: dict) -> str:
    before, after = _floats(rows["before"]), _floats(rows["after"])
    n = rows["n"]
    fig = _figure(9.5, 3.6)
    ax = fig.subplots()
    index = np.arange(n)
    raster = n > _RASTER_ABOVE
    ax.scatter(
        index,
        1e3 * before,
        s=10,
        color="#8c959f",
        alpha=0.6,
        label="before",
        marker="o",
        lw=0,
        rasterized=raster,
    )
    for k, (name, members) in enumerate(groups.items()):
        label = "after" if len(groups) == 1 else f"after · {name}"
        ax.scatter(
            index[members],
            1e3 * after[members],
            s=12,
            color=_COLOURS[k % len(_COLOURS)],
            label=label,
            lw=0,
            rasterized=raster,
        )
    marked = _downweighted_rows(rows, report)
    if marked:
        ax.scatter(
            index[marked],
            1e3 * after[marked],
            s=60,
            facecolors="none",
            edgecolors="#d1242f",
            lw=1.0,
            label="down-weighted",
        )
    positive = np.concatenate([before, after])
    if np.any(np.isfinite(positive) & (positive > 0)):
        ax.set_yscale("log")
    ax.set_xlabel("configuration (data order)")
    ax.set_ylabel("residual (mm)")
    ax.set_xlim(-0.5, n - 0.5)
    _style_axes(ax)
    fig.legend(loc="outside upper center", fontsize=7, ncols=min(4, len(groups) + 2), frameon=False)
    return _svg(fig, "Residual size per configuration, before and after calibration")


def _downweighted_rows(rows: dict, report: dict) -> list[int]:
    wanted = set()
    for entry in report.get("downweighted") or []:
        if isinstance(entry, dict):
            wanted.add((entry.get("term", 0), entry.get("configuration")))
    return [i for i in range(rows["n"]) if (rows["term"][i], rows["configuration"][i]) in wanted]


def _residual_histogram(rows: dict, groups: dict) -> str:
    before, after = _floats(rows["before"]), _floats(rows["after"])
    fig = _figure(9.5, 3.2)
    axes = fig.subplots(1, 2, sharey=True)
    for ax, values, title in ((axes[0], before, "before"), (axes[1], after, "after")):
        good = values[np.isfinite(values)]
        positive = good[good > 0]
        log = positive.size > 1 and positive.max() / positive.min() > 20
        if log:
            bins = np.geomspace(positive.min(), positive.max(), 31) * 1e3
            ax.set_xscale("log")
        else:
            bins = 30
        stacks = [
            1e3 * values[members][np.isfinite(values[members])] for members in groups.values()
        ]
        if log:
            stacks = [s[s > 0] for s in stacks]
        ax.hist(
            stacks,
            bins=bins,
            stacked=True,
            color=[_COLOURS[k % len(_COLOURS)] for k in range(len(stacks))],
            label=list(groups),
        )
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("residual (mm)")
        _style_axes(ax)
    axes[0].set_ylabel("configurations")
    if len(groups) > 1:
        axes[1].legend(fontsize=7, framealpha=0.85)
    return _svg(fig, "Distribution of residual sizes (stacked by tool and plane/point label)")


def _orientation_scatter(rows: dict, groups: dict) -> str:
    before = _floats(rows["orientation_before"])
    after = _floats(rows["orientation_after"])
    fig = _figure(9.5, 3.0)
    ax = fig.subplots()
    index = np.arange(rows["n"])
    raster = rows["n"] > _RASTER_ABOVE
    ax.scatter(
        index,
        1e3 * before,
        s=10,
        color="#8c959f",
        alpha=0.6,
        label="before",
        lw=0,
        rasterized=raster,
    )
    for k, (name, members) in enumerate(groups.items()):
        ax.scatter(
            index[members],
            1e3 * after[members],
            s=12,
            color=_COLOURS[k % len(_COLOURS)],
            label="after" if len(groups) == 1 else f"after · {name}",
            lw=0,
            rasterized=raster,
        )
    values = np.concatenate([before, after])
    if np.any(np.isfinite(values) & (values > 0)):
        ax.set_yscale("log")
    ax.set_xlabel("configuration (data order)")
    ax.set_ylabel("orientation error (mrad)")
    ax.set_xlim(-0.5, rows["n"] - 0.5)
    _style_axes(ax)
    fig.legend(loc="outside upper center", fontsize=7, ncols=min(4, len(groups) + 1), frameon=False)
    return _svg(fig, "Orientation error per configuration (pose data)")


def _rms(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(values**2))) if values.size else math.nan


def _residual_table(rows: dict, groups: dict) -> str:
    """RMS and maximum per group, computed here from the report's per-configuration sizes."""
    before, after = _floats(rows["before"]), _floats(rows["after"])
    scale_name, scale = _length_unit(float(np.nanmax(np.abs(after))) if rows["n"] else 0.0)
    head = (
        "<tr><th>group</th><th class='num'>configurations</th>"
        f"<th class='num'>RMS before ({scale_name})</th>"
        f"<th class='num'>RMS after ({scale_name})</th>"
        f"<th class='num'>median after ({scale_name})</th>"
        f"<th class='num'>max after ({scale_name})</th></tr>"
    )
    body = []
    for name, members in groups.items():
        b, a = before[members], after[members]
        good = a[np.isfinite(a)]
        stats = (
            _rms(b),
            _rms(a),
            float(np.median(good)) if good.size else math.nan,
            float(np.max(good)) if good.size else math.nan,
        )
        cells = "".join(_num_td(v, _fmt(v / scale, 5)) for v in stats)
        body.append(f"<tr><td>{_e(name)}</td>{_num_td(len(members))}{cells}</tr>")
    return (
        "<h3>Per group</h3><p class='hint'>Computed on this page from the report's "
        "per-configuration sizes (RMS over configurations, not over rows).</p>"
        f"<table class='data'><thead>{head}</thead><tbody>{''.join(body)}</tbody></table>"
    )


# ----------------------------------------------------------------------------- parameters


def _scaled_text(kind: str, value, degrees: bool = False) -> str:
    """A change or std in the display unit of its kind (mm, mrad, ...), the unit after it and,
    for an angle change, the same in degrees beneath."""
    unit, scale = _CHANGE_UNITS[kind]
    if not _finite(value):
        return _fmt(value)
    text = f"{_fmt(value / scale, 6)} <span class='si'>{unit}</span>"
    if degrees and kind == "angle":
        text += f"<span class='alt'>{_fmt(math.degrees(value), 5)}°</span>"
    return text


def _parameter_section(report: dict) -> str:
    identified = report["identified"]
    if not isinstance(identified, dict) or not all(
        isinstance(v, dict) for v in identified.values()
    ):
        raise ValueError("report key 'identified' is not an object of name -> {nominal, ...}")
    if not identified:
        return "<p>No parameter was identified.</p>"
    flagged = set(report.get("flagged") or [])
    implausible = set(_names(report.get("implausible")))
    has_prior = any("prior_std" in v for v in identified.values())
    has_share = any("data_share" in v for v in identified.values())
    has_rel = any("relative_std_percent" in v for v in identified.values())
    rows = []
    for order, (name, entry) in enumerate(identified.items()):
        nominal, estimate, std = entry.get("nominal"), entry.get("estimate"), entry.get("std")
        change = estimate - nominal if _finite(nominal) and _finite(estimate) else None
        z = abs(change) / std if change is not None and _finite(std) and std > 0 else None
        rows.append((order, name, entry, change, z))
    ranked = sorted((r for r in rows if r[4] is not None), key=lambda r: -r[4])
    top = {r[1] for r in ranked[:_TOP_MOVERS]}
    z_max = max((r[4] for r in ranked), default=1.0)
    rows.sort(key=lambda r: (r[4] is None, -(r[4] or 0.0), r[0]))

    head = [
        "<th data-sort='num'>#</th>",
        "<th data-sort='text'>parameter</th>",
        "<th class='num' data-sort='num'>nominal</th>",
        "<th class='num' data-sort='num'>estimate</th>",
        "<th class='num' data-sort='num'>change<br><span class='unit'>mm · mrad (°)</span></th>",
        "<th class='num' data-sort='num'>std<br><span class='unit'>mm · mrad</span></th>",
        "<th class='num' data-sort='num'>|change| / std</th>",
    ]
    if has_rel:
        head.append("<th class='num' data-sort='num'>std %</th>")
    if has_prior:
        head.append(
            "<th class='num' data-sort='num'>prior std<br><span class='unit'>mm · mrad</span></th>"
        )
    if has_share:
        head.append("<th data-sort='num'>data share</th>")
    body = []
    for order, name, entry, change, z in rows:
        kind = parameter_kind(name)
        si = _SI_UNITS[kind]
        nominal, estimate, std = entry.get("nominal"), entry.get("estimate"), entry.get("std")
        classes = []
        notes = []
        if name in top:
            classes.append("top")
            notes.append("<span class='tag top'>moved most</span>")
        if name in flagged:
            classes.append("flagged")
            notes.append("<span class='tag warn'>poorly determined</span>")
        if name in implausible:
            classes.append("implausible")
            notes.append("<span class='tag bad'>implausible</span>")

        def value_cell(v, kind=kind, si=si):
            text = _fmt(v, 10) + (f" <span class='si'>{si}</span>" if si else "")
            if kind == "angle" and _finite(v):
                text += f"<span class='alt'>{_fmt(math.degrees(v), 7)}°</span>"
            return _num_td(v, text)

        cells = [
            _num_td(order),
            f"<td class='name' title='{_e(kind)}'>{_e(name)}{''.join(notes)}</td>",
            value_cell(nominal),
            value_cell(estimate),
            _num_td(change, _scaled_text(kind, change, degrees=True)),
            _num_td(std, _scaled_text(kind, std)),
            _num_td(z, _z_cell(z, z_max)),
        ]
        if has_rel:
            cells.append(
                _num_td(
                    entry.get("relative_std_percent"), _fmt(entry.get("relative_std_percent"), 4)
                )
            )
        if has_prior:
            prior = entry.get("prior_std")
            cells.append(_num_td(prior, _scaled_text(kind, prior)))
        if has_share:
            cells.append(_share_cell(entry.get("data_share")))
        cls = f' class="{" ".join(classes)}"' if classes else ""
        body.append(f'<tr data-name="{_e(name)}"{cls}>{"".join(cells)}</tr>')
    legend = (
        "<p class='hint'>Sorted by |estimate − nominal| / std, largest first (click a column "
        "heading to sort by it). Nominal and estimate are in the report's units (rad, m); "
        "changes and standard deviations of angles in mrad (degrees in grey), of lengths in "
        "mm, of gains in thousandths. The "
        f"{min(_TOP_MOVERS, len(ranked))} parameters that moved most in units of their std "
        "are highlighted.</p>"
    )
    prior = report.get("prior")
    prior_html = ""
    if isinstance(prior, dict) and prior:
        items = ", ".join(f"{_e(k)} = {_fmt(v)}" for k, v in prior.items())
        prior_html = f"<p class='hint'>Prior (name → sigma, report units): {items}</p>"
    elif not has_prior:
        prior_html = "<p class='hint'>Prior standard deviations and data shares: "
        prior_html += f"{_NOT_IN_REPORT} (no prior given).</p>"
    table = (
        f"<table class='data sortable' id='parameters-table'><thead><tr>{''.join(head)}</tr>"
        f"</thead><tbody>{''.join(body)}</tbody></table>"
    )
    return legend + prior_html + "<div class='scroll'>" + table + "</div>"


def _z_cell(z, z_max: float) -> str:
    if z is None:
        return "–"
    # Bar length on a log scale from 1 to the largest ratio: ratios span decades.
    top = math.log10(max(z_max, 10.0))
    width = 100 * min(max(math.log10(max(z, 1.0)) / top, 0.0), 1.0)
    return (
        f"<span class='zwrap'><span class='zbar' style='width:{width:.1f}%'></span></span>"
        f"<span>{_fmt(z, 4)}</span>"
    )


def _share_cell(share) -> str:
    if not _finite(share):
        return _num_td(share)
    width = 100 * min(max(share, 0.0), 1.0)
    text = (
        f"<span class='share'><span style='width:{width:.1f}%'></span></span>"
        f"<span class='sharetext'>{_fmt(share, 6)}</span>"
    )
    return _num_td(share, text, cls="num sharecell")


def _names(value) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if isinstance(value, dict):
        return [str(k) for k in value]
    if isinstance(value, list):
        out = []
        for item in value:
            out.append(str(item.get("name", item)) if isinstance(item, dict) else str(item))
        return out
    return [str(value)]


# ----------------------------------------------------------------------------- correlation


def _correlation_section(report: dict) -> str:
    correlation = report.get("correlation")
    if correlation is None:
        return _not_in_report(
            "The correlation matrix of the identified parameters",
            "(report key 'correlation': {names, matrix})",
        )
    if not isinstance(correlation, dict) or "names" not in correlation:
        raise ValueError('report key \'correlation\' is not {"names": [...], "matrix": [...]}')
    names = [str(n) for n in correlation["names"]]
    try:
        matrix = np.array(
            [[v if v is not None else np.nan for v in row] for row in correlation["matrix"]],
            dtype=float,
        )
    except (KeyError, TypeError, ValueError):
        raise ValueError(
            "report key 'correlation': 'matrix' is not a list of number rows"
        ) from None
    n = len(names)
    if matrix.shape != (n, n):
        raise ValueError(
            f"report key 'correlation': the matrix is {matrix.shape}, not {n} x {n} (its names)"
        )
    if n == 0:
        return "<p>The correlation matrix is empty.</p>"
    size = min(max(4.0, 0.26 * n + 2.2), 11.0)
    fig = _figure(size + 1.0, size)
    ax = fig.subplots()
    image = ax.imshow(matrix, cmap="RdBu_r", vmin=-1, vmax=1, interpolation="nearest")
    ax.set_xticks(range(n), names, rotation=90, fontsize=max(5, 9 - n // 12))
    ax.set_yticks(range(n), names, fontsize=max(5, 9 - n // 12))
    colourbar = fig.colorbar(image, ax=ax, shrink=0.8)
    colourbar.set_label("correlation coefficient", fontsize=8)
    colourbar.ax.tick_params(labelsize=7)
    plot = _svg(fig, "Correlation of the identified parameters (posterior)")
    pairs = [
        (abs(matrix[i, j]), i, j)
        for i in range(n)
        for j in range(i + 1, n)
        if math.isfinite(matrix[i, j])
    ]
    pairs.sort(reverse=True)
    rows = "".join(
        f"<tr><td>{_e(names[i])}</td><td>{_e(names[j])}</td>"
        f"{_num_td(float(matrix[i, j]), _fmt(float(matrix[i, j]), 6))}</tr>"
        for _, i, j in pairs[:10]
    )
    table = (
        "<h3>Strongest correlations</h3><table class='data'><thead><tr><th>parameter</th>"
        f"<th>parameter</th><th class='num'>correlation</th></tr></thead><tbody>{rows}</tbody>"
        "</table>"
        if rows
        else ""
    )
    return f"<div class='split'>{plot}<div>{table}</div></div>"


# ----------------------------------------------------------------------------- other sections


def _regrouping_section(report: dict) -> str:
    dropped = list(report["non_identifiable"] or [])
    regrouping = report.get("regrouping")
    parts = []
    if dropped:
        names = ", ".join(f"<code>{_e(n)}</code>" for n in dropped)
        parts.append(
            f"<p>{len(dropped)} parameter(s) cannot be identified from these data and keep "
            f"their nominal values: {names}.</p>"
        )
    else:
        parts.append("<p>Every parameter is identifiable from these data.</p>")
    if regrouping is None:
        parts.append(_not_in_report("Regrouping relations"))
    elif isinstance(regrouping, dict):
        lines = []
        for kept, relation in regrouping.items():
            if not relation:
                continue
            terms = "".join(
                f" <span class='op'>{'+' if c >= 0 else '−'}</span> "
                f"<span data-value='{_e(_exact(c))}'>{_fmt(abs(c), 8)}</span>·"
                f"<code>{_e(name)}</code>"
                for name, c in relation.items()
                if _finite(c)
            )
            lines.append(
                f"<li data-kept='{_e(kept)}'><code>{_e(kept)}</code><sub>base</sub> = "
                f"<code>{_e(kept)}</code>{terms}</li>"
            )
        if lines:
            parts.append(
                "<p class='hint'>What each identified value really estimates: the kept "
                "parameter plus the dropped ones it absorbs (kept name → {dropped name: "
                "coefficient}).</p>"
                f"<ul class='relations'>{''.join(lines)}</ul>"
            )
        else:
            parts.append("<p>No identified parameter absorbs a dropped one.</p>")
    return "".join(parts)


def _robust_section(report: dict) -> str:
    parts = []
    loss = report.get("loss")
    if loss is not None:
        parts.append(f"<p>Loss: <strong>{_e(loss)}</strong>.</p>")
    downweighted = report.get("downweighted")
    if downweighted is None:
        parts.append(_not_in_report("Down-weighted rows"))
    elif not downweighted:
        parts.append("<p>No configuration was down-weighted.</p>")
    else:
        rows = "".join(
            f"<tr>{_num_td(d.get('term'))}{_num_td(d.get('configuration'))}"
            f"{_num_td(d.get('weight'), _fmt(d.get('weight'), 6))}</tr>"
            for d in downweighted
            if isinstance(d, dict)
        )
        parts.append(
            f"<p>{len(downweighted)} configuration(s) down-weighted by the robust loss "
            "(ringed in the residual plot when the report has residuals):</p>"
            "<table class='data'><thead><tr><th class='num'>term</th>"
            "<th class='num'>configuration</th><th class='num'>weight</th></tr></thead>"
            f"<tbody>{rows}</tbody></table>"
        )
    rejected = report.get("rejected")
    if rejected:
        rows = "".join(
            f"<tr>{_num_td(d.get('term'))}{_num_td(d.get('configuration'))}"
            f"{_num_td(d.get('label'))}{_num_td(d.get('size'), _fmt(d.get('size'), 4))}"
            f"{_num_td(d.get('median'), _fmt(d.get('median'), 4))}</tr>"
            for d in rejected
            if isinstance(d, dict)
        )
        parts.append(
            f"<p class='warnline'>{len(rejected)} configuration(s) rejected as gross outliers "
            "(residual above 8 x the median of their data; left out of the fit): check those "
            "rows, or calibrate with <code>--outliers keep</code>.</p>"
            "<table class='data'><thead><tr><th class='num'>term</th>"
            "<th class='num'>configuration</th><th class='num'>point / plane</th>"
            "<th class='num'>residual (m)</th><th class='num'>median (m)</th></tr></thead>"
            f"<tbody>{rows}</tbody></table>"
        )
    flagged = report.get("flagged")
    if flagged is None:
        parts.append(_not_in_report("Flagged parameters"))
    elif flagged:
        names = ", ".join(f"<code>{_e(n)}</code>" for n in flagged)
        parts.append(
            f"<p class='warnline'>Relative standard deviation above 50% (poorly determined by "
            f"these data): {names}.</p>"
        )
    else:
        parts.append("<p>No parameter is flagged as poorly determined.</p>")
    if "implausible" in report:
        names = _names(report["implausible"])
        if names:
            listed = ", ".join(f"<code>{_e(n)}</code>" for n in names)
            parts.append(
                f"<p class='badline'>Implausible moves (beyond the plausibility bounds): "
                f"{listed}.</p>"
            )
        else:
            parts.append("<p>No implausible move.</p>")
    return "".join(parts)


def _planes_section(report: dict) -> str:
    planes = report["planes"]
    if not planes:
        return "<p>No plane in this calibration.</p>"
    rows = []
    for plane in planes:
        if not isinstance(plane, dict):
            raise ValueError("report key 'planes' holds an entry that is not an object")
        normal = plane.get("normal")
        normal_cells = (
            "".join(_num_td(v, _fmt(v, 10)) for v in normal)
            if isinstance(normal, list) and len(normal) == 3
            else "<td>–</td>" * 3
        )
        known = plane.get("known")
        kind = "known" if known else ("identified" if known is not None else "–")
        rows.append(
            f"<tr data-plane='{_e(plane.get('id'))}'>{_num_td(plane.get('id'))}"
            f"<td>{kind}</td>"
            + "".join(_num_td(plane.get(k), _fmt(plane.get(k), 10)) for k in ("a", "b", "c"))
            + normal_cells
            + _num_td(plane.get("offset"), _fmt(plane.get("offset"), 10))
            + "</tr>"
        )
    return (
        "<p class='hint'>a x + b y + c z + 1 = 0 (1/m; blank for a plane through the origin), "
        "and the same plane as n · x = offset (m).</p>"
        "<table class='data'><thead><tr><th class='num'>id</th><th></th><th class='num'>a</th>"
        "<th class='num'>b</th><th class='num'>c</th><th class='num'>n<sub>x</sub></th>"
        "<th class='num'>n<sub>y</sub></th><th class='num'>n<sub>z</sub></th>"
        "<th class='num'>offset (m)</th></tr></thead>"
        f"<tbody>{''.join(rows)}</tbody></table>"
    )


def _provenance(report: dict, command: str | None, extra: list[tuple[str, str]]) -> str:
    import jaxcal

    version = report.get("version")
    items = []
    command = command if command is not None else report.get("command")
    if command:
        items.append(("command", f"<pre class='command'>{_e(command)}</pre>"))
    else:
        items.append(("command", f"<span class='missing'>{_NOT_IN_REPORT}</span>"))
    if version is not None:
        text = f"jaxcal {_e(version)}"
        if str(version) != jaxcal.__version__:
            text += f" (this page: jaxcal {_e(jaxcal.__version__)})"
        items.append(("version", text))
    else:
        items.append(
            (
                "version",
                f"jaxcal {_e(jaxcal.__version__)} (this page; the report "
                "does not say which version wrote it)",
            )
        )
    items += extra
    rows = "".join(f"<tr><th>{_e(k)}</th><td>{v}</td></tr>" for k, v in items)
    return f"<table class='kv'>{rows}</table>"


def _summary_cards(report: dict) -> str:
    cards = []
    status = report["status"]
    cards.append(
        _card(
            "status",
            f"<span class='badge {_status_class(status)}'>{_e(status)}</span>",
            _e(report.get("message") or ""),
            "status",
            status,
        )
    )
    cards.append(
        _card(
            "method / solver",
            f"{_e(report['method'])} / {_e(report['solver'])}",
            _e(f"loss {report['loss']}") if report.get("loss") else "",
        )
    )
    cards.append(
        _card("iterations", _fmt(report["iterations"]), "", "iterations", report["iterations"])
    )
    for key, label in (("rms_before", "RMS before"), ("rms_after", "RMS after")):
        value = report[key]
        sub = f"{_fmt(value, 10)} m" if _finite(value) else ""
        if key == "rms_after" and _finite(value) and _finite(report["rms_before"]) and value > 0:
            sub += f" · {_fmt(report['rms_before'] / value, 3)}× smaller"
        cards.append(_card(label, _length(value), sub, key, value))
    holdout = report.get("holdout")
    if isinstance(holdout, dict):
        for key, label in (
            ("rms", "held-out RMS"),
            ("mean", "held-out mean"),
            ("max", "held-out max"),
        ):
            value = holdout.get(key)
            cards.append(
                _card(
                    label,
                    _length(value),
                    f"{_fmt(value, 10)} m · {_fmt(holdout.get('n_configs'))} configurations",
                    f"holdout.{key}",
                    value,
                )
            )
    else:
        cards.append(
            _card(
                "held-out validation",
                f"<span class='missing'>{_NOT_IN_REPORT}</span>",
                "calibrate --holdout F",
            )
        )
    sigma = report.get("sigma")
    cards.append(
        _card(
            "sigma",
            _length(sigma) if sigma is not None else "–",
            f"{_fmt(sigma, 10)} (report units)" if sigma is not None else _NOT_IN_REPORT,
            "sigma" if sigma is not None else "",
            sigma,
        )
    )
    if "noise" in report:
        noise = report["noise"]
        estimated = report.get("noise_estimated")
        sub = ""
        if estimated is not None:
            sub = "estimated from the residuals" if estimated else "given (--noise)"
        shown = _length(noise) if _finite(noise) else _e(json.dumps(_json_ready(noise)))
        cards.append(_card("noise", shown, sub, "noise", noise if _finite(noise) else None))
    else:
        cards.append(_card("noise", f"<span class='missing'>{_NOT_IN_REPORT}</span>"))
    for key, label, digits in (
        ("condition_number", "condition number", 6),
        ("rank", "rank", 6),
        ("n_configs", "configurations", 6),
        ("n_rows", "rows", 6),
    ):
        value = report.get(key)
        if value is None:
            cards.append(_card(label, f"<span class='missing'>{_NOT_IN_REPORT}</span>"))
        else:
            cards.append(_card(label, _fmt(value, digits), "", key, value))
    excitation = report.get("data_excitation")
    if isinstance(excitation, dict) and excitation:
        sub = ", ".join(f"{_e(k.replace('_', ' '))} {_fmt(v, 4)}" for k, v in excitation.items())
        cards.append(_card("data excitation", "checked", sub))
    return f"<div class='cards'>{''.join(cards)}</div>"


def _other_keys(report: dict) -> str:
    others = {k: v for k, v in report.items() if k not in _SHOWN_KEYS}
    if not others:
        return ""
    rows = "".join(
        f"<tr><th>{_e(k)}</th><td><code>{_e(_short_json(v))}</code></td></tr>"
        for k, v in others.items()
    )
    return _section(
        "other",
        "Other report keys",
        f"<p class='hint'>Keys this page has no section for, as in the report.</p>"
        f"<table class='kv'>{rows}</table>",
    )


def _short_json(value, limit: int = 400) -> str:
    text = json.dumps(_json_ready(value))
    return text if len(text) <= limit else text[: limit - 1] + "…"


# ----------------------------------------------------------------------------- pages


def _check_report(report) -> None:
    if not isinstance(report, dict):
        raise ValueError("not a calibration report: a JSON object is expected")
    missing = [k for k in REQUIRED_KEYS if k not in report]
    if missing:
        raise ValueError(
            f"not a calibration report: missing key(s) {', '.join(missing)} "
            "(write one with 'jaxcal calibrate ... --report REPORT.json')"
        )
    kinds = {
        "identified": (dict, "an object"),
        "non_identifiable": (list, "a list"),
        "planes": (list, "a list"),
        "method": (str, "a string"),
        "solver": (str, "a string"),
        "status": (str, "a string"),
    }
    for key, (kind, what) in kinds.items():
        if not isinstance(report[key], kind):
            raise ValueError(f"not a calibration report: key '{key}' is not {what}")


def calibration_page(report: dict, *, command: str | None = None, notes: Iterable[str] = ()) -> str:
    """One self-contained HTML page for a calibration report (INTERFACE.md section 5 keys,
    plus whatever optional ones it has). ``command``: the command line that produced the
    report (default: the report's ``command`` key); ``notes``: sentences shown with the
    residuals (e.g. why they are missing). A report without the required keys, or with a
    malformed optional one, raises ValueError naming the key."""
    _check_report(report)
    status = report["status"]
    notes = list(notes)
    title = f"Calibration — {report['method']} / {report['solver']}"
    robot = report.get("robot")
    subtitle = f"robot {robot}" if robot else ""
    sections = [
        _section("summary", "Summary", _summary_cards(report)),
        _section("residuals", "Residuals", _residual_section(report, notes)),
        _section("parameters", "Identified parameters", _parameter_section(report)),
        _section("correlation", "Correlation", _correlation_section(report)),
        _section("non-identifiable", "Non-identifiable parameters", _regrouping_section(report)),
        _section("robust", "Down-weighted rows and flags", _robust_section(report)),
        _section("planes", "Planes", _planes_section(report)),
    ]
    extra = []
    if robot:
        extra.append(("robot", f"<code>{_e(robot)}</code>"))
    data = report.get("data")
    if data:
        files = data if isinstance(data, list) else [data]
        extra.append(("data", "<br>".join(f"<code>{_e(d)}</code>" for d in files)))
    if report.get("units"):
        extra.append(("units", _e(report["units"])))
    sections.append(_section("provenance", "Provenance", _provenance(report, command, extra)))
    other = _other_keys(report)
    if other:
        sections.append(other)
    nav = [
        ("summary", "Summary"),
        ("residuals", "Residuals"),
        ("parameters", "Parameters"),
        ("correlation", "Correlation"),
        ("non-identifiable", "Non-identifiable"),
        ("robust", "Flags"),
        ("planes", "Planes"),
        ("provenance", "Provenance"),
    ]
    if other:
        nav.append(("other", "Other"))
    banner = ""
    if status != "converged":
        message = report.get("message") or ""
        banner = (
            f"<div class='banner {_status_class(status)}'>Status <strong>{_e(status)}</strong>"
            f"{': ' + _e(message) if message else ''}. Treat these estimates with care.</div>"
        )
    meta = {
        "page": "calibration",
        "command": command if command is not None else report.get("command"),
        "notes": notes,
    }
    return _page(
        title,
        subtitle,
        status,
        nav,
        banner + "".join(sections),
        _json_script("report-data", report) + _json_script("page-meta", meta),
    )


def study_page(
    summary: list[dict], study: dict | None = None, *, command: str | None = None
) -> str:
    """One self-contained HTML page for a Monte Carlo study: ``summary`` is summary.json (a
    cell each), ``study`` the study.json beside it (study file, seed, devices) when there is
    one. The convergence and accuracy plots and the table of every cell with all its keys."""
    if not isinstance(summary, list) or not all(isinstance(e, dict) for e in summary):
        raise ValueError("not a study summary: a JSON list of cells (objects) is expected")
    if not summary:
        raise ValueError("not a study summary: it has no cell")
    missing = [k for k in ("method", "solver") if any(k not in e for e in summary)]
    if missing:
        raise ValueError(f"not a study summary: cells without key(s) {', '.join(missing)}")
    study = study if isinstance(study, dict) else None
    cells = len(summary)
    trials = sum(e.get("trials") or 0 for e in summary if _finite(e.get("trials")))
    rates = [e["converged_rate"] for e in summary if _finite(e.get("converged_rate"))]
    worst = min(rates) if rates else None
    status = "converged" if worst is not None and worst >= 0.95 else "mixed"
    cards = [
        _card("cells", str(cells), "", "cells", cells),
        _card("trials", _fmt(trials), "over all cells", "trials", trials),
        _card(
            "converged rate",
            (
                f"{_fmt(100 * min(rates), 4)} %"
                if rates and min(rates) == max(rates)
                else f"{_fmt(100 * min(rates), 4)}–{_fmt(100 * max(rates), 4)} %"
                if rates
                else "–"
            ),
            "lowest–highest cell",
        ),
        _card("methods", _e(", ".join(sorted({str(e["method"]) for e in summary})))),
        _card("solvers", _e(", ".join(sorted({str(e["solver"]) for e in summary})))),
    ]
    if study:
        for key in ("seed", "trials"):
            if key in study:
                cards.append(
                    _card(f"study {key}", _fmt(study[key]), "", f"study.{key}", study[key])
                )
    plots = "".join(_study_plots(summary))
    sections = [
        _section("overview", "Overview", f"<div class='cards'>{''.join(cards)}</div>"),
        _section("plots", "Convergence and accuracy", plots),
        _section("cells", "Cells", _cell_table(summary)),
    ]
    extra = []
    if study:
        for key, value in study.items():
            if key in ("seed", "trials"):
                continue
            shown = (
                "<br>".join(f"<code>{_e(v)}</code>" for v in value)
                if isinstance(value, list)
                else f"<code>{_e(value)}</code>"
            )
            extra.append((key, shown))
    else:
        extra.append(("study.json", f"<span class='missing'>{_NOT_IN_REPORT}</span>"))
    prov = _provenance({"command": command} if command else {}, command, extra)
    sections.append(_section("provenance", "Provenance", prov))
    nav = [
        ("overview", "Overview"),
        ("plots", "Plots"),
        ("cells", "Cells"),
        ("provenance", "Provenance"),
    ]
    title = "Monte Carlo calibration study"
    subtitle = str(study.get("study")) if study and study.get("study") else ""
    data = _json_script("report-data", {"summary": summary, "study": study})
    data += _json_script("page-meta", {"page": "study", "command": command})
    return _page(
        title,
        subtitle,
        status,
        nav,
        "".join(sections),
        data,
        status_text=(
            "all cells ≥ 95 % converged"
            if status == "converged"
            else f"lowest cell {_fmt(100 * worst, 4)} % converged"
            if worst is not None
            else "no converged rate"
        ),
    )


def _study_plots(summary: list[dict]) -> list[str]:
    varies = {
        key: len({e.get(key) for e in summary}) > 1 for key in ("noise", "n_configs", "error_level")
    }

    def series_key(e, *keys):
        parts = [f"{e['method']} / {e['solver']}"]
        for key, label in (("noise", "noise"), ("n_configs", "N")):
            if key in keys and varies[key]:
                parts.append(f"{label} {_fmt(e.get(key), 3)}")
        return ", ".join(parts)

    out = []
    fig = _figure(10.5, 4.4)
    ax = fig.subplots()
    plotted = False
    groups: dict[str, list] = {}
    for e in summary:
        groups.setdefault(series_key(e, "noise", "n_configs"), []).append(e)
    series = sorted(groups.items())
    for k, (name, entries) in enumerate(series):
        points = sorted(
            (e["initial_error_median_m"], 100 * e["converged_rate"])
            for e in entries
            if _finite(e.get("initial_error_median_m")) and _finite(e.get("converged_rate"))
        )
        if points:
            x, y = zip(*points, strict=True)
            ax.plot(
                x,
                y,
                "o-" if "/ lm" in name else "s--",
                ms=4,
                lw=1.3,
                color=_colour(k, len(series)),
                label=name,
            )
            plotted = True
    if plotted:
        ax.set_xscale("log")
        ax.axhline(95, color="grey", lw=0.8, ls=":")
        fig.legend(loc="outside right upper", fontsize=7, frameon=False)
    else:
        ax.text(
            0.5,
            0.5,
            "no cell has both an initial error and a converged rate",
            ha="center",
            transform=ax.transAxes,
        )
    ax.set_xlabel("median initial position error of the data configurations (m)")
    ax.set_ylabel("converged trials (%)")
    ax.set_ylim(-3, 103)
    _style_axes(ax)
    out.append(_svg(fig, "Convergence rate against initial error (dotted: 95 %)"))

    for axis_key, label, other in (
        ("noise", "sensor / probe noise (m)", "n_configs"),
        ("n_configs", "number of configurations", "noise"),
    ):
        if not varies[axis_key]:
            value = summary[0].get(axis_key)
            out.append(
                f"<p class='hint'>Accuracy against {_e(label.split(' (')[0])}: this study "
                f"varies no {_e(axis_key)} (all cells {_e(_fmt(value))}).</p>"
            )
            continue
        fig = _figure(10.5, 4.0)
        ax = fig.subplots()
        groups = {}
        for e in summary:
            groups.setdefault(series_key(e, other), []).append(e)
        plotted = False
        series = sorted(groups.items())
        for k, (name, entries) in enumerate(series):
            # Several error levels share an abscissa: keep the smallest level's cell.
            best: dict = {}
            for e in sorted(entries, key=lambda e: e.get("error_level") or 0.0):
                xv, yv = e.get(axis_key), e.get("final_rms_median_m")
                if _finite(xv) and xv > 0 and _finite(yv) and yv > 0:
                    best.setdefault(xv, yv)
            if len(best) >= 2:
                x, y = zip(*sorted(best.items()), strict=True)
                ax.plot(x, y, "o-", ms=4, lw=1.3, color=_colour(k, len(series)), label=name)
                plotted = True
        if plotted:
            if axis_key == "noise":  # noise spans decades; numbers of configurations do not
                ax.set_xscale("log")
            ax.set_yscale("log")
            fig.legend(loc="outside right upper", fontsize=7, frameon=False)
        else:
            ax.text(
                0.5,
                0.5,
                "fewer than two positive values to plot",
                ha="center",
                transform=ax.transAxes,
            )
        ax.set_xlabel(label)
        ax.set_ylabel("median held-out residual RMS (m)")
        _style_axes(ax)
        out.append(_svg(fig, f"Accuracy against {label.split(' (')[0]} (smallest error level)"))
    return out


def _cell_table(summary: list[dict]) -> str:
    keys: list[str] = []
    for entry in summary:
        for key in entry:
            if key not in keys:
                keys.append(key)
    text_keys = {k for k in keys if any(isinstance(e.get(k), str) for e in summary)}
    head = "".join(
        f"<th data-sort='{'text' if k in text_keys else 'num'}'"
        f"{'' if k in text_keys else ' class=num'}>{_e(k.replace('_', ' '))}</th>"
        for k in keys
    )
    rows = []
    for entry in summary:
        cells = []
        for key in keys:
            value = entry.get(key)
            if key in text_keys or isinstance(value, str):
                cells.append(
                    f"<td data-key='{_e(key)}' data-value='{_e(_exact(value))}'>"
                    f"{_e(_fmt(value))}</td>"
                )
                continue
            extra = f" data-key='{_e(key)}'"
            cls = "num"
            if key == "converged_rate" and _finite(value):
                cls += " " + ("ok" if value >= 0.95 else "warn" if value >= 0.8 else "bad")
            cells.append(_num_td(value, _fmt(value, 6), cls=cls, extra=extra))
        rows.append(f"<tr>{''.join(cells)}</tr>")
    return (
        "<p class='hint'>Every key of every cell of summary.json, as written (lengths in "
        "m; converged rate as a fraction). Click a heading to sort.</p>"
        f"<div class='scroll'><table class='data sortable' id='cells-table'><thead><tr>{head}"
        f"</tr></thead><tbody>{''.join(rows)}</tbody></table></div>"
    )


_CSS = """
:root{--fg:#1f2328;--muted:#59636e;--line:#d1d9e0;--bg:#fff;--soft:#f6f8fa;--accent:#0969da;
--ok:#1a7f37;--okbg:#dafbe1;--warn:#9a6700;--warnbg:#fff8c5;--bad:#cf222e;--badbg:#ffebe9}
*{box-sizing:border-box}
body{margin:0;font:14px/1.5 system-ui,-apple-system,"Segoe UI",Roboto,"Helvetica Neue",Arial,
sans-serif;color:var(--fg);background:var(--bg)}
header{position:sticky;top:0;z-index:5;background:#24292f;color:#fff;padding:10px 28px;
display:flex;align-items:center;gap:18px;flex-wrap:wrap;box-shadow:0 1px 3px rgba(0,0,0,.25)}
header h1{font-size:17px;margin:0;font-weight:600}
header .subtitle{color:#c9d1d9;font-size:13px}
header nav{margin-left:auto;display:flex;gap:12px;flex-wrap:wrap}
header nav a{color:#c9d1d9;text-decoration:none;font-size:13px}
header nav a:hover{color:#fff;text-decoration:underline}
header .badge{font-size:13px}
main{max-width:1320px;margin:0 auto;padding:8px 28px 48px}
section{margin-top:28px;scroll-margin-top:64px}
h2{font-size:19px;font-weight:600;border-bottom:1px solid var(--line);padding-bottom:4px}
h3{font-size:15px;font-weight:600;margin:18px 0 6px}
a.anchor{color:var(--line);text-decoration:none;margin-right:8px;font-weight:400}
a.anchor:hover{color:var(--accent)}
.badge{display:inline-block;padding:1px 10px;border-radius:999px;font-weight:600;
border:1px solid transparent}
.badge.ok{background:var(--okbg);color:var(--ok);border-color:#aceebb}
.badge.warn{background:var(--warnbg);color:var(--warn);border-color:#f5e0a0}
.badge.bad{background:var(--badbg);color:var(--bad);border-color:#ffcecb}
.banner{margin:18px 0 0;padding:12px 16px;border-radius:6px;border:1px solid;font-size:15px}
.banner.warn{background:var(--warnbg);border-color:#d4a72c;color:#4d2d00}
.banner.bad{background:var(--badbg);border-color:#ff8182;color:#82071e}
.cards{display:grid;grid-template-columns:repeat(auto-fill,minmax(190px,1fr));gap:10px}
.card{border:1px solid var(--line);border-radius:6px;padding:8px 12px;background:var(--soft)}
.card .label{color:var(--muted);font-size:12px;text-transform:uppercase;letter-spacing:.04em}
.card .value{font-size:18px;font-weight:600;font-variant-numeric:tabular-nums}
.card .sub{color:var(--muted);font-size:12px;font-variant-numeric:tabular-nums;
overflow-wrap:anywhere}
table{border-collapse:collapse;font-variant-numeric:tabular-nums}
table.data{font-size:13px;margin:6px 0}
table.data th,table.data td{padding:3px 10px;border-bottom:1px solid var(--line);
text-align:left;vertical-align:top;white-space:nowrap}
table.data thead th{position:sticky;top:0;background:var(--soft);font-weight:600;
border-bottom:2px solid var(--line)}
table.data .num,table.data th.num{text-align:right}
table.data tbody tr:hover{background:#f3f6fa}
table.sortable th[data-sort]{cursor:pointer}
table.sortable th[data-sort]:hover{color:var(--accent)}
th .unit{font-weight:400;color:var(--muted);font-size:11px}
td .alt{display:block;color:var(--muted);font-size:11px;line-height:1.2}
td .si{color:var(--muted);font-size:11px}
td.name{font-family:ui-monospace,SFMono-Regular,Menlo,Consolas,monospace;font-size:12.5px}
td.kind{color:var(--muted)}
tr.top td{background:#eef5ff}
tr.top td.name{font-weight:700}
tr.flagged td.name{color:var(--warn)}
tr.implausible td{background:var(--badbg)}
td.ok{color:var(--ok);font-weight:600}td.warn{color:var(--warn);font-weight:600}
td.bad{color:var(--bad);font-weight:600}
.zwrap{display:inline-block;width:70px;text-align:left;margin-right:6px;vertical-align:middle}
.zbar{display:block;height:8px;background:#9ec5fe;border-radius:2px}
td.name .tag{display:block;width:max-content;margin-top:1px;font-family:system-ui,sans-serif}
.share{display:inline-block;width:60px;height:8px;background:#eaeef2;border-radius:2px;
vertical-align:middle;margin-right:6px;overflow:hidden}
.share span{display:block;height:100%;background:#2da44e}
.tag{font-size:11px;padding:0 6px;border-radius:4px;white-space:nowrap}
.tag.top{background:#ddf4ff;color:#0550ae}.tag.warn{background:var(--warnbg);color:var(--warn)}
.tag.bad{background:var(--badbg);color:var(--bad)}
.scroll{overflow-x:auto}
table.kv th{text-align:left;padding:4px 14px 4px 0;color:var(--muted);font-weight:600;
vertical-align:top;white-space:nowrap}
table.kv td{padding:4px 0;overflow-wrap:anywhere}
pre.command{margin:0;padding:8px 12px;background:var(--soft);border:1px solid var(--line);
border-radius:6px;white-space:pre-wrap;overflow-wrap:anywhere;font-size:12.5px}
code{font-family:ui-monospace,SFMono-Regular,Menlo,Consolas,monospace;font-size:12.5px}
figure.plot{margin:10px 0 18px}
figure.plot svg{max-width:100%;height:auto;display:block}
figcaption{color:var(--muted);font-size:12px;margin-top:2px}
.split{display:flex;gap:24px;flex-wrap:wrap;align-items:flex-start}
.split>figure{flex:1 1 560px;max-width:760px}
.missing{color:var(--muted);font-style:italic}
.card .value .missing{font-size:14px;font-weight:400}
.note{background:var(--warnbg);border:1px solid #d4a72c;border-radius:6px;padding:8px 12px}
.hint{color:var(--muted);font-size:12.5px;margin:4px 0 8px}
.warnline{color:var(--warn)}.badline{color:var(--bad);font-weight:600}
ul.relations{font-size:13px;columns:2 420px;padding-left:18px}
ul.relations li{break-inside:avoid;margin-bottom:3px}
footer{color:var(--muted);font-size:12px;text-align:center;padding:24px}
@media print{header{position:static}table.data thead th{position:static}}
"""

# Click a heading to sort its table (numbers by data-value); a second click reverses.
_JS = """
document.querySelectorAll('table.sortable').forEach(function(table){
  table.querySelectorAll('th[data-sort]').forEach(function(th, col){
    th.title = 'sort by this column';
    th.addEventListener('click', function(){
      var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
      var num = th.dataset.sort === 'num', dir = th.dataset.dir === 'asc' ? -1 : 1;
      th.dataset.dir = dir === 1 ? 'asc' : 'desc';
      function key(row){
        var cell = row.cells[col], v = cell.dataset.value;
        if (!num) return cell.textContent;
        var x = parseFloat(v); return isNaN(x) ? Infinity : x;
      }
      rows.sort(function(a, b){
        var x = key(a), y = key(b);
        return (x < y ? -1 : x > y ? 1 : 0) * dir;
      });
      rows.forEach(function(r){ body.appendChild(r); });
    });
  });
});
"""


def _page(
    title: str,
    subtitle: str,
    status: str,
    nav: list[tuple[str, str]],
    body: str,
    data: str,
    status_text: str | None = None,
) -> str:
    import jaxcal

    links = "".join(f"<a href='#{a}'>{_e(t)}</a>" for a, t in nav)
    badge = f"<span class='badge {_status_class(status)}'>{_e(status_text or status)}</span>"
    sub = f"<span class='subtitle'>{_e(subtitle)}</span>" if subtitle else ""
    return (
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<meta name='generator' content='jaxcal {_e(jaxcal.__version__)}'>"
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>"
        f"<header><h1>{_e(title)}</h1>{badge}{sub}<nav>{links}</nav></header>"
        f"<main>{body}</main>"
        f"<footer>jaxcal {_e(jaxcal.__version__)} · a self-contained page: no file or "
        "network resource is needed to view it</footer>"
        f"{data}<script>{_JS}</script></body></html>\n"
    )
