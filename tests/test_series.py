"""A service's series on disk: every row back, in order, whatever the block size."""

import numpy as np

from isp_hil.series import SeriesWriter


def test_rows_come_back_by_name_across_blocks(tmp_path):
    writer = SeriesWriter(tmp_path / "s.f64", {"k": 1, "q": 3})
    n = 2 * SeriesWriter.BLOCK_ROWS + 5  # two full blocks and a partial one
    for k in range(n):
        writer.append((k, k + 0.25, k + 0.5, -k))
    assert writer.rows == n
    cols = writer.finish()
    assert cols["k"].shape == (n,) and cols["q"].shape == (n, 3)
    np.testing.assert_array_equal(cols["k"], np.arange(n))
    np.testing.assert_array_equal(cols["q"][:, 2], -np.arange(n))
    assert not (tmp_path / "s.f64").exists()


def test_memory_stays_one_block(tmp_path):
    writer = SeriesWriter(tmp_path / "s.f64", {"row": 21})
    for k in range(3 * SeriesWriter.BLOCK_ROWS):
        writer.append(np.full(21, k))
        if k == SeriesWriter.BLOCK_ROWS:
            on_disk = (tmp_path / "s.f64").stat().st_size
    assert on_disk == SeriesWriter.BLOCK_ROWS * 21 * 8  # the first block is out
    assert len(writer.finish()["row"]) == 3 * SeriesWriter.BLOCK_ROWS
