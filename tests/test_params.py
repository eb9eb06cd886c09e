"""Parameters: the paper's values as defaults, TOML and command-line overrides, clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.errors import InputError, UnknownNameError
from pipeline.params import Params, load_params


def test_defaults_are_the_published_values() -> None:
    p = Params()
    assert p.contact.tau_t == 0.3
    assert (p.optimize.lambda_a, p.optimize.lambda_r, p.optimize.lambda_t, p.optimize.lambda_i) == (
        150.0, 20.0, 25.0, 100.0)
    assert p.sample.roll_angles_deg == (0.0, 90.0, 180.0, 270.0)
    assert p.sample.approach_distances_m == (0.0, 0.01, 0.02, 0.03)
    assert p.sample.keep_per_seed == 2


def test_toml_then_command_line_overrides(tmp_path: Path) -> None:
    toml = tmp_path / "p.toml"
    toml.write_text("[optimize]\nlambda_a = 120\nmax_iterations = 10\n[sample]\nroll_angles_deg = [0, 180]\n")
    p = load_params(toml, ["optimize.lambda_a=90", "contact.contactdb_sigmoid=true"])
    assert p.optimize.lambda_a == 90.0
    assert p.optimize.max_iterations == 10
    assert p.sample.roll_angles_deg == (0.0, 180.0)
    assert p.contact.contactdb_sigmoid is True
    assert p.optimize.lambda_r == 20.0


def test_unknown_parameter_lists_what_exists(tmp_path: Path) -> None:
    with pytest.raises(UnknownNameError, match="lambda_q.*available: .*lambda_a"):
        load_params(None, ["optimize.lambda_q=1"])
    with pytest.raises(UnknownNameError, match="available: contact, optimize, prepare"):
        load_params(None, ["optimise.lambda_a=1"])


@pytest.mark.parametrize("bad", ["optimize.lambda_a", "lambda_a=3", "optimize.max_iterations=2.5",
                                 "optimize.lambda_a=abc"])
def test_malformed_overrides_are_clear_errors(bad: str) -> None:
    with pytest.raises(InputError):
        load_params(None, [bad])


def test_bad_toml_names_the_file(tmp_path: Path) -> None:
    toml = tmp_path / "broken.toml"
    toml.write_text("[optimize\n")
    with pytest.raises(InputError, match="broken.toml is not valid TOML"):
        load_params(toml)
    with pytest.raises(InputError, match="does not exist"):
        load_params(tmp_path / "absent.toml")


def test_an_unknown_qp_solver_lists_the_installed_ones() -> None:
    import qpsolvers

    with pytest.raises(UnknownNameError, match=r"unknown QP solver 'daqq' in --set: \[optimize\]; available: .*daqp"):
        load_params(None, ["optimize.solver=daqq"])
    other = next((name for name in qpsolvers.available_solvers if name != "daqp"), None)
    if other is not None:
        assert load_params(None, [f"optimize.solver={other}"]).optimize.solver == other
