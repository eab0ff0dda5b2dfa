"""``natnav css-plot`` writes the scale-space map and the dominant-point plots."""

from __future__ import annotations

from pathlib import Path

from services.extractor.plot import cli


def test_css_plot_writes_pngs(tmp_path: Path, data_dir: Path) -> None:
    rc = cli(["--data", str(data_dir), "--run", "1", "--scan", "412", "-o", str(tmp_path)])
    assert rc == 0
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert "scan412_overview.png" in names
    assert any(n.endswith("_scalespace.png") for n in names)
    assert any(n.endswith("_points.png") for n in names)
    for p in tmp_path.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert p.stat().st_size > 5000


def test_css_plot_bad_scan_index(tmp_path: Path, data_dir: Path) -> None:
    assert cli(["--data", str(data_dir), "--scan", "100000", "-o", str(tmp_path)]) == 2
    assert cli(["--data", str(tmp_path), "--scan", "1", "-o", str(tmp_path)]) == 2
