"""A service's series on disk: every row back, in order, whatever the block size."""

import numpy as np

from isp_hil.runtime.series import SeriesWriter


def test_rows_come_back_by_name_across_blocks(tmp_path):
    writer = SeriesWriter(tmp_path / "s.f64", {"k": 1, "q": 3})
    n = 2 * SeriesWriter.BLOCK_ROWS + 5  # two full blocks and a partial one
    for k in range(n):
        writer.append((k, k + 0.25, k + 0.5, -k))
    assert writer.rows == n
    writer.save(tmp_path / "s.npz", steps=n)
    assert not (tmp_path / "s.f64").exists()
    saved = np.load(tmp_path / "s.npz")
    assert int(saved["steps"]) == n
    assert saved["k"].shape == (n,) and saved["q"].shape == (n, 3)
    np.testing.assert_array_equal(saved["k"], np.arange(n))
    np.testing.assert_array_equal(saved["q"][:, 2], -np.arange(n))


def test_a_run_without_rows_saves_empty_columns(tmp_path):
    writer = SeriesWriter(tmp_path / "s.f64", {"k": 1, "q": 3})
    cols = writer.save(tmp_path / "s.npz")
    assert cols["k"].shape == (0,) and np.load(tmp_path / "s.npz")["q"].shape == (0, 3)


def test_memory_stays_one_block(tmp_path):
    writer = SeriesWriter(tmp_path / "s.f64", {"row": 21})
    for k in range(3 * SeriesWriter.BLOCK_ROWS):
        writer.append(np.full(21, k))
        if k == SeriesWriter.BLOCK_ROWS:
            on_disk = (tmp_path / "s.f64").stat().st_size
    assert on_disk == SeriesWriter.BLOCK_ROWS * 21 * 8  # the first block is out
    assert len(writer.save(tmp_path / "s.npz")["row"]) == 3 * SeriesWriter.BLOCK_ROWS
