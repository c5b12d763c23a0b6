"""``hil analyze mobility`` / ``stiffness``: JSON contracts, plots, and bad input → exit code 2."""
import argparse
import json
import math

import numpy as np
import pytest

from control import planar_chain
from control.mobility import endpoint_mobility
from hil.cli.analyze import register

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run(argv, capsys):
    """A tiny `hil analyze` parser around register(); returns (exit code, stdout, stderr)."""
    parser = argparse.ArgumentParser(prog="hil analyze")
    register(parser.add_subparsers(dest="command", required=True))
    try:
        args = parser.parse_args(argv)
        code = args.func(args)
    except SystemExit as exc:  # argparse rejects malformed values with exit code 2
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def test_mobility_json_contract(capsys, tmp_path):
    plot = tmp_path / "arm.png"
    code, out, _ = run(["mobility", "--links", "0.5,0.4,0.3", "--density", "2.5",
                        "--q", "30,60,-45", "--json", "--plot", str(plot)], capsys)
    assert code == 0
    res = json.loads(out)
    arm = planar_chain([0.5, 0.4, 0.3], density=2.5)
    q = np.radians([30.0, 60.0, -45.0])
    W = endpoint_mobility(arm, q)
    np.testing.assert_allclose(res["W"], W, rtol=1e-12)
    np.testing.assert_allclose(res["eigenvalues"], np.linalg.eigvalsh(W), rtol=1e-10)
    assert math.isclose(res["effective_mass_x"], 1.0 / W[0, 0], rel_tol=1e-12)
    assert math.isclose(res["effective_mass_y"], 1.0 / W[1, 1], rel_tol=1e-12)
    phi = np.cumsum(q)
    np.testing.assert_allclose(res["endpoint"], [np.dot([0.5, 0.4, 0.3], np.cos(phi)),
                                                 np.dot([0.5, 0.4, 0.3], np.sin(phi))], atol=1e-12)
    assert res["plot"] == str(plot) and plot.read_bytes()[:8] == PNG_MAGIC


def test_mobility_default_density_is_one_and_singular_arm_has_null_mass(capsys):
    code, out, _ = run(["mobility", "--links", "0.5,0.4", "--q", "0,0", "--json"], capsys)
    res = json.loads(out)
    assert code == 0 and res["density"] == 1.0
    assert res["effective_mass_x"] is None  # infinite along a straight arm: JSON null
    assert res["effective_mass_y"] > 0 and res["eigenvalues"][0] == 0.0
    code, out, _ = run(["mobility", "--links", "0.5,0.4", "--q", "30,90"], capsys)
    assert code == 0 and "effective mass" in out and "1/kg" in out


def test_stiffness_json_contract(capsys, tmp_path):
    code, out, _ = run(["stiffness", "--links", "0.5,0.4", "--q", "20,100", "--json"], capsys)
    assert code == 0
    res = json.loads(out)
    c2 = math.cos(math.radians(100.0))  # in the band −0.8 ≤ cos θ2 ≤ 0: isotropic is reachable
    jtj = [[0.25 + 0.16 + 0.4 * c2, 0.2 * c2 + 0.16], [0.2 * c2 + 0.16, 0.16]]
    np.testing.assert_allclose(res["K0"], jtj, rtol=1e-12)
    bi, mono = res["biarticular"], res["monoarticular"]
    assert bi["reachable"] is True and mono["reachable"] is False
    assert math.isclose(bi["Kt"], 0.2 * c2 + 0.16, rel_tol=1e-12)
    assert math.isclose(bi["Ks"] + bi["Kt"], jtj[0][0], rel_tol=1e-12)
    assert math.isclose(bi["Ke"] + bi["Kt"], 0.16, rel_tol=1e-12)
    assert set(mono) >= {"reachable", "Ks", "Ke"} and set(bi) >= {"reachable", "Ks", "Ke", "Kt"}
    assert res["map"] is None
    mapfile = tmp_path / "map.png"
    code, out, _ = run(["stiffness", "--links", "0.5,0.4", "--q", "20,100", "--kx", "200,0,100",
                        "--map", str(mapfile), "--json"], capsys)
    res = json.loads(out)
    assert code == 0 and mapfile.read_bytes()[:8] == PNG_MAGIC
    assert res["map"]["file"] == str(mapfile) and 0.0 <= res["map"]["fraction_reachable_biarticular"] <= 1.0
    np.testing.assert_allclose(res["Kx"], [[200.0, 0.0], [0.0, 100.0]])


def test_stiffness_not_reachable_reports_closest_values(capsys):
    code, out, _ = run(["stiffness", "--links", "0.5,0.4", "--q", "20,40", "--json"], capsys)
    bi = json.loads(out)["biarticular"]  # cos 40° > 0: Ke would be negative
    assert code == 0 and bi["reachable"] is False and bi["residual"] > 0
    assert min(bi["Ks"], bi["Ke"], bi["Kt"]) >= 0.0


@pytest.mark.parametrize("argv, option, fragment", [
    (["mobility", "--links", "0.5,-0.4", "--q", "1,2"], "--links", "-0.4 is not > 0"),
    (["mobility", "--links", "0.5,abc", "--q", "1,2"], "--links", "'abc' is not a number"),
    (["mobility", "--links", "0.5,0.4", "--q", "1,2,3"], "--q", "one relative joint angle"),
    (["mobility", "--links", "0.5,0.4", "--q", "1,nan"], "--q", "is not finite"),
    (["mobility", "--links", "0.5,0.4", "--density", "0", "--q", "1,2"], "--density", "positive"),
    (["stiffness", "--links", "0.5,0.4,0.3", "--q", "1,2"], "--links", "2 are needed"),
    (["stiffness", "--links", "0.5,0.4", "--q", "1,2", "--kx", "1,0"], "--kx", "3 are needed"),
    (["stiffness", "--links", "0.5,0.4", "--q", "1,2", "--kx", "1,5,1"], "--kx", "positive semi-definite"),
])
def test_bad_input_exits_2_naming_argument_value_and_what_is_allowed(capsys, argv, option, fragment):
    code, out, err = run(argv, capsys)
    assert code == 2 and out == ""
    assert option in err and fragment in err
    value = argv[argv.index(option) + 1]
    assert value in err or all(v in err for v in value.split(","))


def test_unwritable_plot_path_is_reported(capsys, tmp_path):
    target = tmp_path / "no" / "such" / "dir.png"
    code, _, err = run(["mobility", "--links", "0.5,0.4", "--q", "1,2", "--plot", str(target)], capsys)
    assert code == 2 and "--plot" in err and "cannot write" in err
