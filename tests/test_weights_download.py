"""Fetching the LPIPS trunk into torch hub's cache: the cache hit, the offline message, a failed
download and torch hub's hash check, all without the network (file:// URLs and stand-ins)."""
import hashlib
import sys
from pathlib import Path

import pytest
import torch

import lpwm.metrics.vgg as vgg
from lpwm.metrics._weights import WeightsNotFoundError, download_to_hub_cache
from lpwm.metrics.vgg import (
    TORCHVISION_FILE,
    VGG16Trunk,
    find_torchvision_vgg16,
    load_torchvision_vgg16,
)


def _empty_cache(monkeypatch, tmp_path) -> Path:
    """An empty TORCH_HOME, no weight variables, downloads allowed -> the hub checkpoint folder."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    monkeypatch.delenv("LPWM_LPIPS_TRUNK", raising=False)
    monkeypatch.delenv("LPWM_OFFLINE", raising=False)
    return tmp_path / "torch_home" / "hub" / "checkpoints"


@pytest.fixture
def hub(monkeypatch, tmp_path):
    """`_empty_cache`, and a guard that fails the test if anything reaches torch hub's
    downloader without the test replacing it."""
    def no_network(*args, **kwargs):
        raise AssertionError(f"a download was attempted: {args}")

    monkeypatch.setattr(torch.hub, "download_url_to_file", no_network)
    return _empty_cache(monkeypatch, tmp_path)


def _trunk_file(path, seed=0):
    torch.manual_seed(seed)
    trunk = VGG16Trunk()
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(trunk.state_dict(), path)
    return trunk


def test_cache_hit_needs_no_network(hub):
    trunk = _trunk_file(hub / TORCHVISION_FILE, seed=1)
    assert find_torchvision_vgg16() == hub / TORCHVISION_FILE
    loaded = load_torchvision_vgg16()
    assert all(torch.equal(a.weight, b.weight) for a, b in zip(loaded.convs(), trunk.convs(), strict=True))


def test_offline_keeps_the_message_and_never_downloads(hub, monkeypatch):
    monkeypatch.setenv("LPWM_OFFLINE", "1")
    with pytest.raises(WeightsNotFoundError) as err:
        find_torchvision_vgg16()
    msg = str(err.value)
    assert TORCHVISION_FILE in msg and str(hub) in msg and "LPWM_LPIPS_TRUNK" in msg
    assert "Downloads are off" in msg and vgg.TORCHVISION_URL in msg
    with pytest.raises(WeightsNotFoundError, match="Downloads are off"):
        find_torchvision_vgg16(download=None)
    with pytest.raises(WeightsNotFoundError, match="given as an argument"):
        find_torchvision_vgg16(hub / "named.pth", download=True)  # a named file is never replaced


def test_missing_trunk_is_fetched_as_torchvision_does(hub, monkeypatch):
    """The stand-in records what torch hub's downloader was asked and writes the file."""
    calls = []

    def fake_download(url, dst, hash_prefix=None, progress=True):
        calls.append((url, dst, hash_prefix, progress))
        _trunk_file(Path(dst), seed=2)

    monkeypatch.setattr(torch.hub, "download_url_to_file", fake_download)
    path = find_torchvision_vgg16()
    assert path == hub / TORCHVISION_FILE and path.is_file()
    assert calls == [("https://download.pytorch.org/models/vgg16-397923af.pth", str(path), "397923af",
                      sys.stderr.isatty())]
    find_torchvision_vgg16()  # now a cache hit
    assert len(calls) == 1


def test_failed_download_says_why(hub, monkeypatch):
    def unreachable(url, dst, hash_prefix=None, progress=True):
        raise OSError("Temporary failure in name resolution")

    monkeypatch.setattr(torch.hub, "download_url_to_file", unreachable)
    with pytest.raises(WeightsNotFoundError, match="download failed: Temporary failure.*LPWM_OFFLINE=1"):
        find_torchvision_vgg16()
    assert not hub.exists() or not any(hub.iterdir())


def test_real_downloader_checks_the_hash(monkeypatch, tmp_path):
    """torch hub's own downloader on a local file:// URL: a matching SHA-256 prefix lands the file
    in the cache; a wrong one (the VGG16 name's prefix on other bytes) leaves nothing behind."""
    hub = _empty_cache(monkeypatch, tmp_path)
    source = tmp_path / "served" / "trunk.pth"
    _trunk_file(source, seed=3)
    digest = hashlib.sha256(source.read_bytes()).hexdigest()
    got = download_to_hub_cache(source.as_uri(), f"trunk-{digest[:8]}.pth")
    assert got == hub / f"trunk-{digest[:8]}.pth" and got.read_bytes() == source.read_bytes()

    monkeypatch.setattr(vgg, "TORCHVISION_URL", source.as_uri())
    with pytest.raises(WeightsNotFoundError, match="invalid hash value"):
        find_torchvision_vgg16()
    assert sorted(p.name for p in hub.iterdir()) == [got.name]  # no vgg16 file, no partial file
