"""HTML reports (INTERFACE.md section 13): pages that are valid, self-contained, and show the
report's own numbers; `jaxcal report` end to end on a real calibration; one-line errors."""

from __future__ import annotations

import json
import math
import re
import shlex
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from props_support import assert_user_error, cli

import jaxcal
from jaxcal._html import calibration_page, study_page
from jaxcal._sweep import Cell, summarise
from jaxcal.cli import main

ROOT = Path(__file__).resolve().parents[1]
PUMA = str(ROOT / "configs" / "puma560.toml")
VOID = {"meta", "br", "hr", "img", "input", "link", "wbr", "col", "area", "base", "source"}


# ----------------------------------------------------------------------------- a tiny DOM


class Node:
    def __init__(self, tag, attrs, parent=None):
        self.tag, self.attrs, self.parent = tag, dict(attrs), parent
        self.children: list = []

    def text(self) -> str:
        return "".join(c if isinstance(c, str) else c.text() for c in self.children)

    def iter(self):
        yield self
        for c in self.children:
            if isinstance(c, Node):
                yield from c.iter()

    def find_all(self, tag=None, **attrs):
        return [
            n
            for n in self.iter()
            if (tag is None or n.tag == tag)
            and all(n.attrs.get(k.replace("_", "-")) == v for k, v in attrs.items())
        ]

    def classes(self) -> set[str]:
        return set((self.attrs.get("class") or "").split())


class Page(HTMLParser):
    """Parses a page into Nodes, recording every tag that closes out of order or stays open."""

    def __init__(self, text: str):
        super().__init__(convert_charrefs=True)
        self.root = Node("#root", {})
        self.node = self.root
        self.errors: list[str] = []
        self.doctype = None
        self.feed(text)
        self.close()
        if self.node is not self.root:
            self.errors.append(f"unclosed <{self.node.tag}>")

    def handle_decl(self, decl):
        self.doctype = decl

    def handle_starttag(self, tag, attrs):
        node = Node(tag, attrs, self.node)
        self.node.children.append(node)
        if tag not in VOID:
            self.node = node

    def handle_startendtag(self, tag, attrs):  # <path ... /> in SVG
        self.node.children.append(Node(tag, attrs, self.node))

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        if self.node.tag != tag:
            self.errors.append(f"</{tag}> closes <{self.node.tag}>")
            return
        self.node = self.node.parent

    def handle_data(self, data):
        self.node.children.append(data)

    def json_block(self, element_id: str):
        (node,) = self.root.find_all("script", id=element_id)
        assert node.attrs.get("type") == "application/json"
        return json.loads(node.text())


def parse(text: str) -> Page:
    page = Page(text)
    assert page.errors == [], page.errors[:5]
    assert page.doctype and page.doctype.lower() == "doctype html"
    return page


def assert_self_contained(page: Page, text: str) -> None:
    """No URL of any kind: every src/href is an in-page anchor or a data: URI, no stylesheet
    or script file, no CSS import or url() other than in-page references."""
    assert "http://" not in text and "https://" not in text
    assert not page.root.find_all("link")
    assert not page.root.find_all("iframe") and not page.root.find_all("object")
    for node in page.root.iter():
        for key, value in node.attrs.items():
            if key in ("src", "href", "xlink:href", "action", "poster", "srcset"):
                assert value is not None and (value.startswith("#") or value.startswith("data:")), (
                    node.tag,
                    key,
                    value,
                )
            if value and "//" in value and not value.startswith("data:") and key != "d":
                raise AssertionError((node.tag, key, value))
    for script in page.root.find_all("script"):
        assert "src" not in script.attrs
    for style in page.root.find_all("style"):
        css = style.text()
        assert "@import" not in css and "@font-face" not in css
        assert all(u.startswith("#") for u in re.findall(r"url\(\s*['\"]?([^)'\"]*)", css))
    for node in page.root.iter():
        style = node.attrs.get("style") or ""
        assert all(u.startswith("#") for u in re.findall(r"url\(\s*['\"]?([^)'\"]*)", style))


NUMBER = re.compile(r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:e[-+]?\d+)?)")


def first_number(text: str) -> float:
    match = NUMBER.match(text.replace("−", "-"))
    assert match, text
    return float(match.group(1))


def table_rows(table: Node) -> tuple[list[str], list[list[Node]]]:
    # A heading's own text, without the unit line beneath it.
    head = [
        " ".join("".join(c for c in th.children if isinstance(c, str)).split())
        for th in table.find_all("thead")[0].find_all("th")
    ]
    rows = [tr.find_all("td") for tr in table.find_all("tbody")[0].find_all("tr")]
    return head, rows


def section(page: Page, anchor: str) -> Node:
    (node,) = page.root.find_all("section", id=anchor)
    return node


# ----------------------------------------------------------------------------- hand-made reports


def full_report() -> dict:
    """A report with every optional key, made by hand: two tools, two planes, a prior."""
    rng = np.random.default_rng(4)
    names = ["plane0.a", "theta0", "r0", "alpha2", "d2", "k3", "d7.smr1", "x7.probe", "base.yaw"]
    identified = {}
    for i, name in enumerate(names):
        nominal = float(rng.normal())
        std = float(10 ** rng.uniform(-6, -4))
        identified[name] = {
            "nominal": nominal,
            "estimate": nominal + float(rng.normal()) * std * (1 + 50 * (i == 4)),
            "std": std,
            "relative_std_percent": float(rng.uniform(0, 5)),
            "prior_std": 1e-3,
            "data_share": float(rng.uniform()),
        }
    n = 40
    term = [0] * 24 + [1] * 16
    a = rng.normal(size=(len(names), len(names)))
    cov = a @ a.T
    d = np.sqrt(np.diag(cov))
    return {
        "method": "position+plane-known",
        "solver": "lm",
        "status": "converged",
        "message": "converged: the step or the cost change fell below tolerance",
        "iterations": 6,
        "rms_before": 0.0031234567891,
        "rms_after": 1.0987654321e-05,
        "sigma": 1.2345678901e-05,
        "n_rows": 88,
        "n_configs": n,
        "rank": len(names),
        "condition_number": 123.456789,
        "identified": identified,
        "non_identifiable": ["theta1", "r1"],
        "regrouping": {"r0": {"r1": 1.0, "theta1": -0.25}, "d2": {}},
        "planes": [
            {
                "id": 0,
                "a": 0.3,
                "b": 0.2,
                "c": -1.5,
                "normal": [0.19, 0.13, -0.97],
                "offset": -0.65,
                "known": True,
            },
            {
                "id": 1,
                "a": None,
                "b": None,
                "c": None,
                "normal": [0.0, 0.0, 1.0],
                "offset": 0.0,
                "known": False,
            },
        ],
        "loss": "huber",
        "downweighted": [{"term": 0, "configuration": 3, "weight": 0.42}],
        "flagged": ["k3"],
        "implausible": [],
        "holdout": {"n_configs": 10, "mean": 1.1e-05, "rms": 1.3e-05, "max": 2.9e-05},
        "noise": 1.0e-05,
        "noise_estimated": True,
        "prior": {"length": 1e-3, "angle": 1e-3},
        "correlation": {"names": names, "matrix": (cov / d[:, None] / d[None]).tolist()},
        "residuals": {
            "term": term,
            "method": ["position", "plane-known"],
            "configuration": list(range(24)) + list(range(16)),
            "label": [None] * 24 + [k % 2 for k in range(16)],
            "tool": [("smr1", "probe")[k % 2] for k in range(24)] + [None] * 16,
            "before": [float(v) for v in np.abs(rng.normal(0, 3e-3, n))],
            "after": [float(v) for v in np.abs(rng.normal(0, 1e-5, n))],
        },
        "command": "jaxcal calibrate robot.toml pos.csv --method position --out 'my cal.toml'",
        "version": "0.0.9",
        "robot": "robot.toml",
        "data": ["pos.csv", "plane.csv"],
        "something_new": {"x": 1},
    }


MINIMAL = {
    "method": "plane-unknown",
    "solver": "gn",
    "status": "max_iterations",
    "iterations": 100,
    "rms_before": 0.002,
    "rms_after": 0.0015,
    "identified": {"theta2": {"nominal": 0.0, "estimate": 0.0123, "std": 0.0004}},
    "non_identifiable": [],
    "planes": [],
}


def study_summary() -> list[dict]:
    """The summary of a study as `jaxcal._sweep.summarise` writes it, for trials made up."""
    cells = [
        Cell(i, m, "lm", lvl, nz, 1e-5, nc)
        for i, (m, lvl, nz, nc) in enumerate(
            (m, lvl, nz, nc)
            for m in ("plane-known", "position")
            for lvl in (0.002, 0.02)
            for nz in (1e-5, 1e-4)
            for nc in (30, 60)
        )
    ]
    rng = np.random.default_rng(1)
    rows = []
    for cell in cells:
        for t in range(4):
            rows.append(
                {
                    "cell": cell.index,
                    "trial": t,
                    "data_ok": 1,
                    "converged": int(rng.uniform() < 0.9),
                    "iterations": int(rng.integers(3, 9)),
                    "initial_error_median_m": float(cell.error_level * 4 * rng.uniform(0.8, 1.2)),
                    "final_rms_m": float(cell.noise * rng.uniform(0.8, 1.2)),
                    "base_error_max": float(rng.uniform(0, 1e-5)),
                    "z_rms": float(rng.uniform(0.8, 1.2)),
                    "shape_error_m": float(rng.uniform(0, 1e-6)),
                }
            )
    return summarise(cells, rows)


# ----------------------------------------------------------------------------- calibration page


@pytest.fixture(scope="module")
def full_page():
    report = full_report()
    text = calibration_page(report)
    return report, text, parse(text)


def test_calibration_page_is_valid_and_self_contained(full_page):
    _, text, page = full_page
    assert_self_contained(page, text)
    assert page.root.find_all("svg"), "plots are inline SVG"
    ids = [n.attrs["id"] for n in page.root.iter() if n.attrs.get("id")]
    assert len(ids) == len(set(ids)), "element ids are unique across plots"
    for anchor in ("summary", "residuals", "parameters", "correlation", "planes", "provenance"):
        assert section(page, anchor).find_all("h2")


def test_calibration_page_carries_the_report_exactly(full_page):
    report, _, page = full_page
    assert page.json_block("report-data") == report


def test_parameter_table_shows_the_reports_numbers(full_page):
    report, _, page = full_page
    (table,) = page.root.find_all("table", id="parameters-table")
    head, _ = table_rows(table)
    col = {h: i for i, h in enumerate(head)}
    assert list(col) == [
        "#",
        "parameter",
        "nominal",
        "estimate",
        "change",
        "std",
        "|change| / std",
        "std %",
        "prior std",
        "data share",
    ]
    shown = {}
    for tr in table.find_all("tbody")[0].find_all("tr"):
        cells = tr.find_all("td")
        shown[tr.attrs["data-name"]] = cells
    assert set(shown) == set(report["identified"])
    # Display units by the contract's names: angles in mrad, lengths in mm, gains in 1e-3.
    units = {"theta0": "mrad", "alpha2": "mrad", "base.yaw": "mrad", "r0": "mm", "d2": "mm"}
    units.update({"d7.smr1": "mm", "x7.probe": "mm", "k3": "×10⁻³", "plane0.a": "1/m"})
    per_unit = {"mrad": 1e-3, "mm": 1e-3, "×10⁻³": 1e-3, "1/m": 1.0}
    for name, entry in report["identified"].items():
        cells = shown[name]
        for key in ("nominal", "estimate"):
            cell = cells[col[key]]
            assert float(cell.attrs["data-value"]) == entry[key]
            assert first_number(cell.text()) == pytest.approx(entry[key], rel=1e-9, abs=1e-12)
        change = entry["estimate"] - entry["nominal"]
        factor = per_unit[units[name]]
        for key in ("change", "std", "prior std"):
            (unit,) = [n.text() for n in cells[col[key]].find_all("span") if "si" in n.classes()]
            assert unit == units[name], (name, key)
        cell = cells[col["change"]]
        assert float(cell.attrs["data-value"]) == change
        assert first_number(cell.text()) * factor == pytest.approx(change, rel=1e-5)
        cell = cells[col["std"]]
        assert float(cell.attrs["data-value"]) == entry["std"]
        assert first_number(cell.text()) * factor == pytest.approx(entry["std"], rel=1e-5)
        cell = cells[col["|change| / std"]]
        assert float(cell.attrs["data-value"]) == pytest.approx(abs(change) / entry["std"])
        assert float(cells[col["std %"]].attrs["data-value"]) == entry["relative_std_percent"]
        assert float(cells[col["prior std"]].attrs["data-value"]) == entry["prior_std"]
        share = cells[col["data share"]]
        assert float(share.attrs["data-value"]) == entry["data_share"]
        assert first_number(share.text()) == pytest.approx(entry["data_share"], rel=1e-5)
    # Sorted by |change| / std, largest first, and the largest highlighted.
    z = {n: abs(e["estimate"] - e["nominal"]) / e["std"] for n, e in report["identified"].items()}
    order = [tr.attrs["data-name"] for tr in table.find_all("tbody")[0].find_all("tr")]
    assert order == sorted(z, key=lambda n: -z[n])
    first = table.find_all("tbody")[0].find_all("tr")[0]
    assert "top" in first.classes() and first.attrs["data-name"] == "d2"
    flagged = [tr for tr in table.find_all("tr") if tr.attrs.get("data-name") == "k3"]
    assert "flagged" in flagged[0].classes()


def test_summary_cards_and_sections_show_the_reports_values(full_page):
    report, text, page = full_page
    cards = {n.attrs["data-key"]: n for n in page.root.find_all("div") if "data-key" in n.attrs}
    for key in ("rms_before", "rms_after", "sigma", "noise", "condition_number", "iterations"):
        assert float(cards[key].attrs["data-value"]) == report[key], key
    for key in ("n_configs", "n_rows", "rank"):
        assert int(cards[key].attrs["data-value"]) == report[key]
    for key in ("mean", "rms", "max"):
        assert float(cards[f"holdout.{key}"].attrs["data-value"]) == report["holdout"][key]
    # rms_before shown as 3.12346 mm and as 0.003123456789 m.
    assert "3.12346 mm" in cards["rms_before"].text()
    assert "0.003123456789 m" in cards["rms_before"].text()
    # Planes: every coefficient and the offset, in order.
    _, rows = table_rows(section(page, "planes").find_all("table")[0])
    for plane, cells in zip(report["planes"], rows, strict=True):
        values = [c.attrs.get("data-value") for c in cells if "data-value" in c.attrs]
        expected = [plane["id"], plane["a"], plane["b"], plane["c"], *plane["normal"]]
        expected.append(plane["offset"])
        assert [None if v == "null" else float(v) for v in values] == expected
    # Regrouping relations: the coefficients of the report.
    for kept, relation in report["regrouping"].items():
        items = section(page, "non-identifiable").find_all("li", data_kept=kept)
        if not relation:
            assert not items
            continue
        coefficients = [
            float(s.attrs["data-value"])
            for s in items[0].find_all("span")
            if "data-value" in s.attrs
        ]
        assert coefficients == list(relation.values())
    robust = section(page, "robust")
    _, rows = table_rows(robust.find_all("table")[0])
    entry = report["downweighted"][0]
    assert [float(c.attrs["data-value"]) for c in rows[0]] == [
        entry["term"],
        entry["configuration"],
        entry["weight"],
    ]
    assert "k3" in robust.text()
    provenance = section(page, "provenance")
    assert provenance.find_all("pre")[0].text() == report["command"]
    assert "jaxcal 0.0.9" in provenance.text() and jaxcal.__version__ in provenance.text()
    assert "something_new" in section(page, "other").text()


def test_residual_groups_split_by_tool_and_label(full_page):
    report, _, page = full_page
    res = report["residuals"]
    table = section(page, "residuals").find_all("table")[0]
    head, rows = table_rows(table)
    groups = {" ".join(r[0].text().split()): r for r in rows}
    after, before = np.array(res["after"]), np.array(res["before"])
    expected = {
        "position · tool smr1": [i for i in range(24) if i % 2 == 0],
        "position · tool probe": [i for i in range(24) if i % 2 == 1],
        "plane-known · plane 0": [24 + k for k in range(16) if k % 2 == 0],
        "plane-known · plane 1": [24 + k for k in range(16) if k % 2 == 1],
    }
    assert set(groups) == set(expected)
    for name, members in expected.items():
        cells = groups[name]
        assert int(cells[1].attrs["data-value"]) == len(members)
        rms_before = math.sqrt(np.mean(before[members] ** 2))
        rms_after = math.sqrt(np.mean(after[members] ** 2))
        assert float(cells[2].attrs["data-value"]) == pytest.approx(rms_before, rel=1e-12)
        assert float(cells[3].attrs["data-value"]) == pytest.approx(rms_after, rel=1e-12)
        assert float(cells[5].attrs["data-value"]) == max(after[members])
    assert "µm" in head[3]
    # Three plots: per configuration, histogram; the correlation heat map elsewhere.
    assert len(section(page, "residuals").find_all("svg")) == 2
    assert len(section(page, "correlation").find_all("svg")) == 1


def test_correlation_section_lists_the_strongest_pair(full_page):
    report, _, page = full_page
    names = report["correlation"]["names"]
    m = np.array(report["correlation"]["matrix"])
    off = np.abs(m - np.diag(np.diag(m)))
    i, j = np.unravel_index(np.argmax(np.triu(off, 1)), m.shape)
    _, rows = table_rows(section(page, "correlation").find_all("table")[0])
    assert [rows[0][0].text(), rows[0][1].text()] == [names[i], names[j]]
    assert float(rows[0][2].attrs["data-value"]) == m[i, j]


def test_minimal_report_says_what_is_missing():
    text = calibration_page(dict(MINIMAL), command="jaxcal calibrate r.toml d.csv")
    page = parse(text)
    assert_self_contained(page, text)
    assert page.json_block("report-data") == MINIMAL
    for anchor in ("residuals", "correlation"):
        assert "not in this report" in section(page, anchor).text(), anchor
    assert "not in this report" in section(page, "summary").text()  # held-out, noise
    assert "jaxcal calibrate r.toml d.csv" in section(page, "provenance").text()
    # A run that did not converge is impossible to miss: a red/amber banner and badge.
    (banner,) = [n for n in page.root.find_all("div") if "banner" in n.classes()]
    assert "warn" in banner.classes() and "max_iterations" in banner.text()
    badge = page.root.find_all("header")[0].find_all("span")[0]
    assert "badge" in badge.classes() and "ok" not in badge.classes()


def test_implausible_status_is_red_and_converged_has_no_banner():
    report = dict(MINIMAL, status="implausible", implausible=["theta2"])
    page = parse(calibration_page(report))
    (banner,) = [n for n in page.root.find_all("div") if "banner" in n.classes()]
    assert "bad" in banner.classes()
    (row,) = page.root.find_all("tr", data_name="theta2")
    assert "implausible" in row.classes()
    page = parse(calibration_page(dict(MINIMAL, status="converged")))
    assert not [n for n in page.root.find_all("div") if "banner" in n.classes()]
    assert "ok" in page.root.find_all("header")[0].find_all("span")[0].classes()


def test_json_block_cannot_be_closed_by_report_text():
    report = dict(MINIMAL, robot="</script><script>alert(1)</script>")
    text = calibration_page(report)
    page = parse(text)
    assert page.json_block("report-data")["robot"] == report["robot"]
    assert len(page.root.find_all("script")) == 3  # report-data, page-meta, the table sorter


@pytest.mark.parametrize(
    "change, fragment",
    [
        (lambda r: r.pop("identified"), "identified"),
        (lambda r: r.update(planes=3), "planes"),
        (
            lambda r: r.update(
                residuals={"configuration": [0, 1], "before": [1.0], "after": [1.0]}
            ),
            "residuals",
        ),
        (lambda r: r.update(correlation={"names": ["theta2"], "matrix": [[1, 0]]}), "correlation"),
    ],
)
def test_malformed_reports_raise_value_error(change, fragment):
    report = json.loads(json.dumps(MINIMAL))
    change(report)
    with pytest.raises(ValueError, match=fragment):
        calibration_page(report)


# ----------------------------------------------------------------------------- study page


def test_study_page_is_valid_and_shows_every_cell_key():
    summary = study_summary()
    study = {"study": "paper.toml", "digest": "abc", "trials": 4, "seed": 3, "devices": ["cpu:0"]}
    text = study_page(summary, study, command="jaxcal report out/summary.json --out s.html")
    page = parse(text)
    assert_self_contained(page, text)
    assert page.json_block("report-data") == json.loads(
        json.dumps({"summary": summary, "study": study})
    )
    assert len(section(page, "plots").find_all("svg")) == 3  # convergence, noise, configs
    (table,) = page.root.find_all("table", id="cells-table")
    head, rows = table_rows(table)
    keys = list(summary[0])
    assert head == [k.replace("_", " ") for k in keys]
    assert len(rows) == len(summary)
    for entry, cells in zip(summary, rows, strict=True):
        for key, cell in zip(keys, cells, strict=True):
            assert cell.attrs["data-key"] == key
            value = entry[key]
            if isinstance(value, str):
                assert cell.text() == value
            elif value is None:
                assert cell.attrs["data-value"] == "null"
            else:
                assert float(cell.attrs["data-value"]) == value
                assert first_number(cell.text()) == pytest.approx(value, rel=1e-5)
    assert "abc" in section(page, "provenance").text()


def test_study_page_without_varied_axes_says_so():
    summary = [e for e in study_summary() if e["noise"] == 1e-5 and e["n_configs"] == 30]
    page = parse(study_page(summary))
    plots = section(page, "plots")
    assert len(plots.find_all("svg")) == 1
    assert "varies no noise" in plots.text() and "varies no n_configs" in plots.text()


# ----------------------------------------------------------------------------- command line


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One real calibration (plane-unknown, PUMA 560) with --report and --html."""
    tmp = tmp_path_factory.mktemp("html")
    data, truth = tmp / "touch.csv", tmp / "true.toml"
    simulate = [
        "simulate",
        PUMA,
        "--method",
        "plane-unknown",
        "--configs",
        "40",
        "--out",
        data,
        "--truth",
        truth,
        "--noise",
        "1e-5",
        "--seed",
        "5",
    ]
    assert main([str(a) for a in simulate]) == 0
    argv = [
        "calibrate",
        PUMA,
        str(data),
        "--method",
        "plane-unknown",
        "--out",
        str(tmp / "cal.toml"),
        "--report",
        str(tmp / "report.json"),
        "--html",
        str(tmp / "calibrate page.html"),
    ]
    assert main(argv) == 0
    return tmp, argv


def test_calibrate_html_matches_its_report(calibrated):
    tmp, argv = calibrated
    report = json.loads((tmp / "report.json").read_text())
    assert shlex.split(report["command"]) == ["jaxcal", *argv]
    assert report["version"] == jaxcal.__version__
    text = (tmp / "calibrate page.html").read_text()
    page = parse(text)
    assert_self_contained(page, text)
    assert page.json_block("report-data") == report
    assert section(page, "provenance").find_all("pre")[0].text() == report["command"]


def test_report_command_end_to_end(calibrated, capsys):
    tmp, _ = calibrated
    out = tmp / "page.html"
    code, stdout, err = cli(*["report", tmp / "report.json", "--out", out])
    assert code == 0, err
    text = out.read_text()
    page = parse(text)
    assert_self_contained(page, text)
    report = json.loads((tmp / "report.json").read_text())
    assert page.json_block("report-data") == report
    rows = {tr.attrs["data-name"]: tr for tr in page.root.find_all("tr") if "data-name" in tr.attrs}
    assert set(rows) == set(report["identified"])
    for name, entry in report["identified"].items():
        values = [c.attrs.get("data-value") for c in rows[name].find_all("td")]
        assert float(values[2]) == entry["nominal"] and float(values[3]) == entry["estimate"]
        assert float(values[5]) == entry["std"]
    (plane,) = report["planes"]
    _, cells = table_rows(section(page, "planes").find_all("table")[0])
    assert [float(c.attrs["data-value"]) for c in cells[0][2:5]] == [
        plane["a"],
        plane["b"],
        plane["c"],
    ]
    # An existing output is kept without --force, replaced with it.
    code, _, err = cli(*["report", tmp / "report.json", "--out", out])
    assert_user_error(code, err, "already exists", "--force")
    code, _, err = cli(*["report", tmp / "report.json", "--out", out, "--force"])
    assert code == 0, err


def test_report_data_recomputes_missing_residuals(calibrated, capsys):
    """A report without per-configuration residuals (an older or trimmed one) and its data
    file: the residuals are recomputed from the report's robot files and planes. The
    calibrated robot's sizes against its identified plane equal those `calibrate` wrote; the
    nominal robot's are scored against the plane fitted to its own points (calibrate started
    from a plane fitted by eq. 12, so those agree closely, not exactly)."""
    from jaxcal._report_cli import residuals_from_data

    tmp, _ = calibrated
    report = json.loads((tmp / "report.json").read_text())
    written = report.pop("residuals")
    path = tmp / "old.json"
    path.write_text(json.dumps(report))
    recomputed = residuals_from_data(report, tmp / "touch.csv", path)
    for key in ("term", "method", "configuration", "label", "tool"):
        assert recomputed[key] == written[key], key
    np.testing.assert_allclose(recomputed["after"], written["after"], rtol=1e-9, atol=1e-15)
    before, nominal = np.asarray(recomputed["before"]), np.asarray(written["before"])
    assert abs(np.sqrt(np.mean(before**2)) / np.sqrt(np.mean(nominal**2)) - 1) < 0.05
    out = tmp / "old.html"
    code, _, err = cli(*["report", path, "--data", tmp / "touch.csv", "--out", out])
    assert code == 0, err
    page = parse(out.read_text())
    assert page.json_block("report-data")["residuals"]["after"] == recomputed["after"]
    assert "recomputed from" in section(page, "residuals").text()
    # Without the robot files the report names, one line says what is missing.
    report["calibrated_robot"] = str(tmp / "gone.toml")
    path.write_text(json.dumps(report))
    code, _, err = cli(*["report", path, "--data", tmp / "touch.csv", "--out", out, "--force"])
    assert_user_error(code, err, "gone.toml", "not found")


def test_report_command_on_a_study_folder(tmp_path, capsys):
    folder = tmp_path / "study"
    folder.mkdir()
    summary = study_summary()
    (folder / "summary.json").write_text(json.dumps(summary))
    study = {"study": "s.toml", "digest": "d1", "trials": 4, "seed": 3, "devices": ["cpu:0"]}
    (folder / "study.json").write_text(json.dumps(study))
    out = tmp_path / "study.html"
    code, _, err = cli(*["report", folder / "summary.json", "--out", out])
    assert code == 0, err
    page = parse(out.read_text())
    block = page.json_block("report-data")
    assert block["study"] == study and block["summary"] == json.loads(json.dumps(summary))
    assert "s.toml" in section(page, "provenance").text()
    _, rows = table_rows(page.root.find_all("table", id="cells-table")[0])
    assert len(rows) == len(summary)


@pytest.mark.parametrize(
    "content, fragments",
    [
        ("not json at all", ("not JSON",)),
        ('{"method": "position"}', ("not a calibration report", "missing key")),
        ("[1, 2]", ("not a study summary",)),
        (
            '{"method": "x", "solver": "lm", "status": "converged", "iterations": 1, '
            '"rms_before": 1, "rms_after": 1, "identified": {"a": 3}, "non_identifiable": [], '
            '"planes": []}',
            ("identified",),
        ),
    ],
)
def test_report_bad_input_is_one_line(tmp_path, capsys, content, fragments):
    path = tmp_path / "bad.json"
    path.write_text(content)
    code, _, err = cli(*["report", path, "--out", tmp_path / "out.html"])
    assert_user_error(code, err, str(path), *fragments)
    assert not (tmp_path / "out.html").exists()


def test_report_missing_file_and_input_as_output(tmp_path, capsys):
    code, _, err = cli(*["report", tmp_path / "none.json", "--out", tmp_path / "o.html"])
    assert_user_error(code, err, "not found")
    path = tmp_path / "r.json"
    path.write_text(json.dumps(MINIMAL))
    code, _, err = cli(*["report", path, "--out", path, "--force"])
    assert_user_error(code, err, "also an input")
    assert json.loads(path.read_text()) == MINIMAL
    code, _, err = cli(
        *["report", path, "--data", tmp_path / "no.csv", "--out", tmp_path / "o.html"]
    )
    assert_user_error(code, err, "no.csv")


# ----------------------------------------------------------------------------- a real browser

CHROMIUM = Path("/usr/bin/chromium")


@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs /usr/bin/chromium (Debian package)")
def test_page_renders_in_headless_chromium(full_page, tmp_path):
    """The page opens offline in a real browser and draws something (not a blank sheet)."""
    from PIL import Image

    _, text, _ = full_page
    page = tmp_path / "page.html"
    page.write_text(text)
    shot = tmp_path / "shot.png"
    subprocess.run(
        [
            str(CHROMIUM),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--screenshot={shot}",
            "--window-size=1280,2400",
            page.as_uri(),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    image = np.asarray(Image.open(shot).convert("L"), dtype=float)
    assert image.shape == (2400, 1280)
    assert image[:60].mean() < 100  # the dark header bar
    assert image.std() > 20  # plots and tables, not a blank page
    shutil.rmtree(tmp_path / "profile", ignore_errors=True)


def test_pose_residuals_per_row_methods_and_many_configurations():
    """Orientation errors get their own plot; ``method`` may be given per row; thousands of
    configurations are rasterised inside the SVG, so the page stays small."""
    n = 3000
    rng = np.random.default_rng(2)
    report = dict(MINIMAL, method="pose", planes=[])
    report["residuals"] = {
        "term": [0] * n,
        "method": ["pose"] * n,
        "configuration": list(range(n)),
        "label": [None] * n,
        "tool": [None] * n,
        "before": [float(v) for v in np.abs(rng.normal(0, 1e-3, n))],
        "after": [float(v) for v in np.abs(rng.normal(0, 1e-5, n))],
        "orientation_before": [float(v) for v in np.abs(rng.normal(0, 1e-3, n))],
        "orientation_after": [float(v) for v in np.abs(rng.normal(0, 1e-5, n))],
    }
    text = calibration_page(report)
    page = parse(text)
    assert_self_contained(page, text)
    residuals = section(page, "residuals")
    assert len(residuals.find_all("svg")) == 3
    assert "orientation error (mrad)" in residuals.text()
    assert len(text) < 1_500_000
    _, rows = table_rows(residuals.find_all("table")[0])
    (row,) = rows
    assert row[0].text() == "pose" and int(row[1].attrs["data-value"]) == n
    rms = math.sqrt(np.mean(np.array(report["residuals"]["after"]) ** 2))
    assert float(row[3].attrs["data-value"]) == pytest.approx(rms, rel=1e-12)
