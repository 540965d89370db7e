"""TUM stamps in the ground truth's clock: export.time_offset, `dlrecon export --gt`, and the header that says which."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from dlrecon.config import ExportConfig
from dlrecon.errors import DlreconError
from dlrecon.export.bundle import RunInputs, tum_stamps
from dlrecon.io.tum import write_trajectory
from pipelines.cli import _gt_time_offset


def inputs(kind: str) -> RunInputs:
    poses = np.tile(np.eye(4), (3, 1, 1))
    return RunInputs(frames=None, intrinsics=None, gmap=None, map_file=None, poses=poses,
                     timestamps=np.array([0.0, 0.1, 0.2]), keyframes=np.array([0, 2]), objects={}, track=None,
                     map=None, source_kind=kind)


def test_stamps_and_header_name_the_clock():
    stamps, note = tum_stamps(inputs("video"), ExportConfig())
    np.testing.assert_array_equal(stamps, [0.0, 0.1, 0.2])
    assert "from 0 s" in note and "--t_offset" in note
    stamps, note = tum_stamps(inputs("video"), ExportConfig(time_offset=1.5))
    np.testing.assert_allclose(stamps, [1.5, 1.6, 1.7])
    assert "ground truth" in note and "1.500000" in note
    _, note = tum_stamps(inputs("tum"), ExportConfig())
    assert "input's own stamps" in note


def test_gt_offset_for_a_video_and_for_a_dataset(tmp_path):
    run = tmp_path / "run"
    (run / "ingest").mkdir(parents=True)
    gt = tmp_path / "gt"
    gt.mkdir()
    write_trajectory(gt / "groundtruth.txt", np.array([7.25, 7.35]), np.tile(np.eye(4), (2, 1, 1)))
    folder = SimpleNamespace(path=run)
    (run / "ingest" / "frames.json").write_text(json.dumps({"source_kind": "video", "timestamps": [0.0, 0.1]}))
    assert _gt_time_offset(folder, gt) == pytest.approx(7.25)
    (run / "ingest" / "frames.json").write_text(json.dumps({"source_kind": "tum", "timestamps": [7.25, 7.35]}))
    assert _gt_time_offset(folder, gt) == 0.0  # a dataset's frames carry its clock already
    with pytest.raises(DlreconError, match="no groundtruth.txt"):
        _gt_time_offset(folder, tmp_path)
