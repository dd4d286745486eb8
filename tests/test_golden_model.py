"""Golden parity of the whole model against the reference implementation's recorded outputs
(tests/golden/<case>): forward, every loss term, gradients and both rollouts."""
import pytest

from lpwm.reference.fixtures import reference_case_dir

CASES = ["dlp", "lpwm", "lpwm_action", "lpwm_language", "lpwm_goal", "lpwm_multiview",
         "lpwm_normrgb", "lpwm_resblock", "lpwm_fc_proj"]


@pytest.mark.parametrize("case", CASES)
def test_reference_case(case):
    path = reference_case_dir(case)
    from lpwm.reference.check import run_checks
    checks = run_checks(path)
    assert len(checks) > 50
    bad = [(c.name, c.diff, c.tol) for c in checks if not c.ok]
    assert not bad, f"{case}: outputs beyond tolerance: {bad}"
    names = {c.name for c in checks}
    assert "dec/rec" in names and "loss/normal/loss" in names
    if case != "dlp":
        assert "rollout/policy/frames" in names and "rollout/latent_action/z_context" in names


def test_cli_reports_failure_exit_code(tmp_path, capsys):
    from lpwm.cli import main
    assert main(["reference-check", str(tmp_path)]) == 2
    assert "not a reference case folder" in capsys.readouterr().err
