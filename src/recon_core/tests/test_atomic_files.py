"""Files written whole or not at all (recon_core.atomic_files)."""

import json

import numpy as np
import pytest

from recon_core.atomic_files import atomic_path, partial_path, write_json_atomically


def test_a_finished_write_replaces_the_file_and_leaves_no_partial(tmp_path):
    target = tmp_path / "eval.json"
    target.write_text("old")
    write_json_atomically(target, {"f_score": 0.9})
    assert json.loads(target.read_text()) == {"f_score": 0.9}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.json"]


def test_a_write_that_fails_leaves_the_old_file_and_no_partial(tmp_path):
    target = tmp_path / "result.json"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="killed"):
        with atomic_path(target) as partial:
            partial.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_the_partial_keeps_the_suffix_so_numpy_writes_the_name_given(tmp_path):
    target = tmp_path / "downtown_0__box__nadir.npz"
    assert partial_path(target).name == "downtown_0__box__nadir.partial.npz"
    with atomic_path(target) as partial:
        np.savez_compressed(partial, points=np.arange(3))
        assert partial.is_file() and not target.exists()  # nothing there until it is whole
    with np.load(target) as data:
        assert data["points"].tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]
