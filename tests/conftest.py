"""Settings for every test: nothing is ever downloaded (lpwm.metrics would fetch the LPIPS trunk
on an online machine; tests that exercise that path replace the network themselves)."""
import pytest


@pytest.fixture(autouse=True)
def _never_download(monkeypatch):
    monkeypatch.setenv("LPWM_OFFLINE", "1")  # inherited by the subprocesses tests start
