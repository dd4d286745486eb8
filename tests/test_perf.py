"""lpwm.perf: where bf16 is native, fast mode's precision, and glibc's retained freed memory."""
import sys

import pytest
import torch

import lpwm.perf as perf


@pytest.mark.parametrize("flags,native", [({"avx2", "fma"}, False), ({"avx2", "amx_bf16"}, True),
                                          ({"avx512f", "avx512_bf16"}, True), (set(), False)])
def test_cpu_bf16_is_native_only_with_amx_or_avx512_bf16(flags, native, monkeypatch):
    monkeypatch.setattr(perf, "cpu_flags", lambda: frozenset(flags))
    assert perf.native_bf16("cpu") is native
    assert perf.fast_dtype("cpu") == (torch.bfloat16 if native else torch.float32)
    with perf.fast_autocast("cpu"):
        y = torch.nn.functional.linear(torch.ones(2, 3), torch.ones(4, 3))
        assert torch.is_autocast_enabled("cpu") is native
    assert y.dtype == (torch.bfloat16 if native else torch.float32)


def test_cpu_flags_read_this_machine():
    flags = perf.cpu_flags()
    assert isinstance(flags, frozenset)
    if sys.platform.startswith("linux"):
        with open("/proc/cpuinfo") as f:
            line = next((ln for ln in f if ln.startswith("flags")), "")
        assert flags == frozenset(line.partition(":")[2].split())


# Run in a fresh process (the heap of the test process depends on the tests before): allocate
# and touch a 256 MB block twice, print how many MB the second free gave back to the kernel.
_FREE_PROBE = """
import os, sys, torch
import lpwm.perf as perf
if sys.argv[1] == "retain":
    assert perf.retain_freed_memory(True)
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
for _ in range(2):
    x = torch.ones(64 * 2 ** 20)
    before = rss()
    del x
    given_back = before - rss()
print(given_back)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_retained_memory_stays_resident_after_a_free():
    """With glibc's defaults a freed 256 MB block goes back to the kernel; retained, it stays
    resident for the next allocation (measured on the process's own resident size)."""
    import subprocess

    def given_back(mode: str) -> float:
        out = subprocess.run([sys.executable, "-c", _FREE_PROBE, mode], capture_output=True,
                             text=True, check=True).stdout
        return float(out.split()[-1])

    assert given_back("glibc") > 200
    assert given_back("retain") < 50
