"""Bad option values on the command line (INTERFACE.md section 5): each is one line
``jaxcal: error: ...`` naming the option, exit 2, nothing printed on stdout, nothing written,
no input touched."""

from __future__ import annotations

from props_support import assert_user_error, cli, fresh_dir


def _option_cases(robot, data, plane_data, folder):
    out, truth = folder / "out.toml", folder / "t.csv"
    ident = ["identifiable", robot, "--method", "position"]
    ident_plane = ["identifiable", robot, "--method", "plane-known"]
    cal = ["calibrate", robot, data, "--method", "position", "--out", out]
    sim = ["simulate", robot, "--method", "position", "--configs", 20, "--out", truth]
    sim += ["--truth", folder / "true.toml"]
    sim_plane = sim[:3] + ["plane-known"] + sim[4:]
    return [
        ([], "no command"),
        (["bogus"], "bogus"),
        (["--bogus"], "--bogus"),
        (["identifiable"], "robot"),
        (["identifiable", robot], "--method"),
        (ident + ["--configs", 0], "--configs"),
        (ident + ["--configs", -3], "--configs"),
        (ident + ["--configs", "x"], "--configs"),
        (ident_plane + ["--plane=1,2"], "--plane"),
        (ident_plane + ["--plane=a,b,c"], "--plane"),
        (ident_plane + ["--plane=0,0,0"], "degenerate"),
        (ident_plane + ["--plane=0,0,0,1"], "normal"),
        (ident_plane + ["--plane=nan,0,1"], "--plane"),
        (ident_plane + ["--plane=1,inf,1"], "--plane"),
        (ident_plane + ["--plane=x:0.3,0.2,-1.5"], "--plane"),
        (ident_plane + ["--plane=0.3,0.2,-1.5", "--plane=0:0.3,0.2,-1.6"], "twice"),
        (["identifiable", robot, "--method", "plane-known", "--plane=0,0,1,1000"], "reach"),
        (["identifiable", robot, "--method", "xx"], "xx"),
        (["identifiable", robot, "--method", "positon"], "positon"),
        (ident + ["--prefer", "r99"], "r99"),
        (ident + ["--prefer", "theta0,theta0"], "twice"),
        (ident + ["--unknown-option"], "--unknown-option"),
        (ident + ["--seed", "x"], "--seed"),
        (cal[:-2], "--out"),
        (cal + ["--solver", "xx"], "xx"),
        (cal + ["--joint-unit", "grad"], "grad"),
        (cal + ["--max-iterations", 0], "--max-iterations"),
        (cal + ["--max-iterations", -5], "--max-iterations"),
        (cal + ["--prefer", "r99"], "r99"),
        (cal + ["--plane=1,2"], "--plane"),
        (cal + ["--add", "position"], "--add"),
        (cal + ["--add", f"position:{data}:-1"], "weight"),
        (cal + ["--add", f"position:{data}:nan"], "--add"),
        (cal + ["--add", f"positon:{data}"], "positon"),
        (cal + ["--add", f"position:{folder / 'nope.csv'}"], "nope.csv"),
        (cal + ["--weight", "x"], "--weight"),
        (["calibrate", robot, data, "--method", "position", "--out", data], "input"),
        (["calibrate", robot, data, "--method", "position", "--out", robot], "input"),
        (["calibrate", robot, data, "--method", "position", "--out", folder], "directory"),
        (cal[:-1] + [folder / "no" / "out.toml"], "does not exist"),
        (cal + ["--report", out], "two outputs"),
        (["calibrate", robot, plane_data, "--method", "plane-known", "--out", out], "--plane"),
        (sim[:4] + sim[6:], "--configs"),
        (sim + ["--configs", 0], "--configs"),
        (sim + ["--configs", -3], "--configs"),
        (sim + ["--error-scale=-1"], "negative"),
        (sim + ["--error-scale=a"], "--error-scale"),
        (sim + ["--error-scale=1,2,3,4"], "--error-scale"),
        (sim + ["--error-scale=nan"], "--error-scale"),
        (sim + ["--noise=x"], "--noise"),
        (sim + ["--noise=-1"], "negative"),
        (sim + ["--noise=1,2,3"], "--noise"),
        (sim + ["--joint-noise", "-1"], "negative"),
        (sim + ["--method", "xx"], "xx"),
        (sim_plane + ["--plane=0,0,0"], "degenerate"),
        (sim + ["--patch=0:0,0,0,0.1"], "plane methods"),
        (sim_plane + ["--patch=0:0,0,0,0.1"], "--plane"),
        (sim_plane + ["--plane=0,0,1,0.1", "--patch=1:0,0,0.1,0.1"], "no plane 1"),
        (sim_plane + ["--plane=0,0,1,0.1", "--patch=0:0,0,0.1,-1"], "radius"),
        (sim_plane + ["--plane=0,0,1,0.1", "--patch=0:0,0,0.1,0.1,120"], "tilt"),
        (sim_plane + ["--plane=0,0,1,0.1", "--patch=0:0,0,0.1"], "--patch"),
        # Options of another method would be ignored: the user would think them applied.
        (ident + ["--plane=0,0,1"], "touches no plane"),
        (ident + ["--distance", "0,1,0.05"], "point data"),
        (cal + ["--distance", "0,1,0.05"], "point data"),
        (cal + ["--anchor", "0,0,0"], "distance method"),
        (sim + ["--anchor", "0,0,0"], "distance method"),
        (cal + ["--free", ""], "names no pattern"),
        (cal + ["--fix", ","], "names no pattern"),
        (["simulate", robot, "--method", "position", "--configs", 5, "--out", out], "--truth"),
        (["paper-example", "--robot", folder / "nope.toml"], "nope.toml"),
        (["sweep"], "study"),
        (["sweep", folder / "nope.toml"], "--out"),
    ]


def test_bad_options_are_one_line_errors(bases, quad_dir, work):
    folder = fresh_dir(work)
    robot = quad_dir / "quad.toml"
    data = bases["position"].path
    before = {p: p.read_bytes() for p in (robot, data)}
    for argv, fragment in _option_cases(robot, data, bases["plane-known"].path, folder):
        code, out, err = cli(*argv)
        assert_user_error(code, err, fragment)
        assert out == "", argv
        assert sorted(folder.iterdir()) == [], (argv, sorted(folder.iterdir()))
    assert {p: p.read_bytes() for p in before} == before


def test_existing_output_needs_force(bases, quad_dir, work):
    folder = fresh_dir(work)
    out = folder / "out.toml"
    out.write_text("keep me\n")
    robot, data = quad_dir / "quad.toml", bases["position"].path
    code, _, err = cli("calibrate", robot, data, "--method", "position", "--out", out)
    assert_user_error(code, err, "--force")
    assert out.read_text() == "keep me\n"
