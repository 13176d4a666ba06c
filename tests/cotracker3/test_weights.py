"""Checkpoint handling: strict loading, the checksum record, clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from tracking import checkpoints
from tracking.cotracker3 import weights
from tracking.cotracker3.online import CoTracker3Online

from .parity import FIXTURES


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """The online fixture weights saved like an official file: wrapped in a ``model`` key."""
    path = FIXTURES / "online_state_fp16.pt"
    if not path.is_file():
        pytest.skip(f"CoTracker3 parity fixtures not available ({path} missing)")
    state = torch.load(path, map_location="cpu", weights_only=True)
    out = tmp_path_factory.mktemp("src") / "scaled_online.pth"
    torch.save({"model": {k: v.float() for k, v in state.items()}}, out)
    return out


def test_check_loads_strictly(source: Path) -> None:
    result = weights.check_weights(source)
    assert result.kind == "online"
    assert result.size == source.stat().st_size
    assert not result.recorded


def test_download_records_and_verifies(source: Path, tmp_path: Path) -> None:
    results = weights.download_weights(tmp_path, ("online",), urls={"online": source.as_uri()})
    assert [r.recorded for r in results] == [True]
    assert (tmp_path / weights.MANIFEST).is_file()
    model = weights.load_model("online", tmp_path / "scaled_online.pth")
    assert isinstance(model, CoTracker3Online)
    # A file that no longer matches its record is refused, naming the file.
    with (tmp_path / "scaled_online.pth").open("ab") as f:
        f.write(b"\0")
    with pytest.raises(weights.WeightsError, match=r"scaled_online\.pth.*differ"):
        weights.check_weights(tmp_path / "scaled_online.pth")


def test_wrong_layout_is_refused(source: Path, tmp_path: Path) -> None:
    state = weights.read_state_dict(source)
    state.pop("corr_mlp.fc2.bias")
    bad = tmp_path / "scaled_online.pth"
    torch.save(state, bad)
    with pytest.raises(weights.WeightsError, match=r"(?s)scaled_online\.pth.*corr_mlp\.fc2\.bias"):
        weights.check_weights(bad)


def test_missing_file_says_how_to_get_it(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="stereotap weights download") as err:
        weights.load_model("offline", tmp_path / "scaled_offline.pth")
    assert weights.URLS["offline"] in str(err.value)
    with pytest.raises(FileNotFoundError, match="is a folder, not a weights file"):
        weights.load_model("offline", tmp_path)


def test_default_dir_follows_environment(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setenv(checkpoints.ENV_DIR, str(tmp_path))
    assert checkpoints.checkpoint_path("online") == tmp_path / "scaled_online.pth"


def test_failed_first_download_is_not_recorded(source: Path, tmp_path: Path) -> None:
    """A download that does not load is neither trusted nor kept, so a retry can succeed."""
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"<html>503 Service Unavailable</html>")
    target = tmp_path / "weights"
    with pytest.raises(weights.WeightsError, match="cannot be read") as refused:
        weights.download_weights(target, ("online",), urls={"online": bad.as_uri()})
    # one short line: torch's own text ran to a page and advised weights_only=False
    assert len(str(refused.value)) < 300 and "weights_only" not in str(refused.value)
    assert not (target / "scaled_online.pth").exists()
    results = weights.download_weights(target, ("online",), urls={"online": source.as_uri()})
    assert [(r.kind, r.recorded) for r in results] == [("online", True)]


def test_unreadable_file_names_torch_reason(tmp_path: Path) -> None:
    """The refusal carries the first line of what torch.load reported, not only its type."""
    torch.save({"w": torch.zeros(256)}, tmp_path / "whole.pth")
    whole = (tmp_path / "whole.pth").read_bytes()
    (tmp_path / "truncated.pth").write_bytes(whole[: len(whole) // 2])
    (tmp_path / "page.pth").write_bytes(b"<html>503 Service Unavailable</html>")
    torch.save({"net": torch.nn.Linear(2, 2)}, tmp_path / "pickled_module.pth")
    reasons = {
        "page.pth": "UnpicklingError: Unsupported operand",
        "truncated.pth": "failed reading zip archive",
        "pickled_module.pth": "Unsupported global: GLOBAL torch.nn.modules.linear.Linear",
    }
    for name, reason in reasons.items():
        with pytest.raises(weights.WeightsError, match="cannot be read") as refused:
            weights.read_state_dict(tmp_path / name)
        message = str(refused.value)
        assert reason in message, message
        assert len(message) < 400 and "\n" not in message and "weights_only" not in message


def test_forced_download_that_fails_keeps_the_good_file(source: Path, tmp_path: Path) -> None:
    """--force verifies the new download before it replaces the file already there."""
    weights.download_weights(tmp_path, ("online",), urls={"online": source.as_uri()})
    dest = tmp_path / "scaled_online.pth"
    good = dest.read_bytes()
    page = tmp_path / "page.html"
    page.write_bytes(b"<html>503 Service Unavailable</html>")
    with pytest.raises(
        weights.WeightsError,
        match=r"scaled_online\.pth\.part: download size/sha256.*differ.*left as it was",
    ):
        weights.download_weights(tmp_path, ("online",), force=True, urls={"online": page.as_uri()})
    assert dest.read_bytes() == good
    assert not (tmp_path / "scaled_online.pth.part").exists()
    assert weights.check_weights(dest).recorded
    # A forced download that verifies replaces the file and is checked against the record.
    results = weights.download_weights(
        tmp_path, ("online",), force=True, urls={"online": source.as_uri()}
    )
    assert [(r.path, r.recorded) for r in results] == [(dest, True)]
    assert dest.read_bytes() == good and not (tmp_path / "scaled_online.pth.part").exists()


def test_download_of_the_wrong_kind_is_refused(source: Path, tmp_path: Path) -> None:
    with pytest.raises(weights.WeightsError, match="holds the online model"):
        weights.download_weights(tmp_path, ("offline",), urls={"offline": source.as_uri()})
    assert not (tmp_path / weights.MANIFEST).exists()


def test_wrong_kind_is_named(source: Path, tmp_path: Path) -> None:
    """Online weights given for the offline model: the error says which file it is."""
    swapped = tmp_path / "scaled_offline.pth"
    swapped.write_bytes(source.read_bytes())
    with pytest.raises(weights.WeightsError, match=r"holds the online model.*scaled_offline\.pth"):
        weights.load_model("offline", swapped)


def test_data_parallel_prefix_is_stripped(source: Path, tmp_path: Path) -> None:
    state = weights.read_state_dict(source)
    wrapped = tmp_path / "scaled_online.pth"
    torch.save({"model": {f"module.{k}": v for k, v in state.items()}}, wrapped)
    model = weights.load_model("online", wrapped)
    assert torch.equal(model.state_dict()["corr_mlp.fc2.bias"], state["corr_mlp.fc2.bias"])


def test_layout_error_is_short(source: Path, tmp_path: Path) -> None:
    """Keys under a foreign prefix: counts and the first few names, not all 376."""
    state = weights.read_state_dict(source)
    bad = tmp_path / "scaled_online.pth"
    torch.save({f"net.{k}": v for k, v in state.items()}, bad)
    with pytest.raises(weights.WeightsError) as err:
        weights.load_model("online", bad)
    message = str(err.value)
    assert "188 missing (time_emb, fnet.conv1.weight" in message
    assert "188 unexpected (net.time_emb" in message
    assert len(message) < 1000, len(message)


def test_home_relative_paths(source: Path, tmp_path: Path, monkeypatch) -> None:
    """A configured '~/...' path is the one the 'auto' backend check found (it expands '~')."""
    monkeypatch.setenv("HOME", str(tmp_path))
    (tmp_path / "scaled_online.pth").write_bytes(source.read_bytes())
    assert isinstance(weights.load_model("online", Path("~/scaled_online.pth")), CoTracker3Online)
    assert weights.check_weights(Path("~/scaled_online.pth")).kind == "online"
    results = weights.download_weights(Path("~/w"), ("online",), urls={"online": source.as_uri()})
    assert results[0].path == tmp_path / "w" / "scaled_online.pth"


def test_check_refuses_a_file_named_for_the_other_kind(source: Path, tmp_path: Path) -> None:
    """'weights check' must not call ok a scaled_offline.pth that the offline model refuses."""
    swapped = tmp_path / "scaled_offline.pth"
    swapped.write_bytes(source.read_bytes())
    with pytest.raises(weights.WeightsError, match=r"named .*offline.*holds the online model"):
        weights.check_weights(swapped)
