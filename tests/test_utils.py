"""lpwm.utils: device names, the Gaussian sampler, atomic files, help text."""
import json
import math
import subprocess
import sys

import pytest
import torch

from lpwm.utils import atomic_write_json, resolve_device, sample_gauss, wrap

HAVE_CUDA = torch.cuda.is_available()


def test_resolve_device_names():
    assert resolve_device("auto") == torch.device("cuda" if HAVE_CUDA else "cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    with pytest.raises(ValueError, match=r"^--device 'gpu0': not a device"):
        resolve_device("gpu0", "--device")


@pytest.mark.skipif(HAVE_CUDA, reason="needs a machine without CUDA")
def test_resolve_device_without_cuda_names_the_option():
    for spec in ("cuda", "cuda:1"):
        with pytest.raises(ValueError, match=rf"^train.device '{spec}': this PyTorch sees no CUDA"):
            resolve_device(spec, "train.device", local_rank=0)


@pytest.mark.skipif(not HAVE_CUDA, reason="needs CUDA")
def test_resolve_device_gpu_index_rules():
    assert resolve_device("cuda") == torch.device("cuda")
    assert resolve_device("cuda", local_rank=0) == torch.device("cuda", 0)
    with pytest.raises(ValueError, match="names one GPU"):
        resolve_device("cuda:0", "train.device", local_rank=0, world_size=2)
    with pytest.raises(ValueError, match="requested but only"):
        resolve_device(f"cuda:{torch.cuda.device_count()}")


def test_sample_gauss_moments():
    mu = torch.full((200_000,), 1.5)
    logvar = torch.full_like(mu, math.log(4.0))  # std 2
    assert sample_gauss(mu, logvar, deterministic=True) is mu
    torch.manual_seed(0)
    z = sample_gauss(mu, logvar, deterministic=False)
    assert z.shape == mu.shape
    assert abs(z.mean().item() - 1.5) < 0.03 and abs(z.std().item() - 2.0) < 0.03
    torch.manual_seed(0)
    assert torch.equal(z, mu + 2.0 * torch.randn_like(mu))  # the reparameterisation itself


def test_atomic_write_json_replaces_and_leaves_nothing_behind(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("old")
    atomic_write_json(path, {"a": [1, 2]})
    assert json.loads(path.read_text()) == {"a": [1, 2]} and path.read_text().endswith("\n")
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]
    with pytest.raises(TypeError):
        atomic_write_json(path, {"a": object()})  # not JSON: the old file stays
    assert json.loads(path.read_text()) == {"a": [1, 2]}
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_wrap_keeps_words_within_88_columns():
    text = " ".join(["word"] * 60)
    lines = wrap(text).split("\n")
    assert all(len(line) <= 88 for line in lines) and " ".join(lines) == text


def test_the_command_line_builds_its_help_without_torch():
    """`lpwm --help` stays fast: lpwm.utils (used by the commands' modules) loads torch only
    inside the helpers that need it."""
    code = ("import sys, lpwm.cli, lpwm.utils; lpwm.cli.build_parser(); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
