import json

import pytest

from gasmap.datasets.inspect import main
from gasmap.errors import ConfigError, InputError

from dsfix import color_image, write_color
from test_sun3d import make_sun3d


def test_text_report(tmp_path, capsys):
    root = make_sun3d(tmp_path / "frag")
    assert main([str(root)]) == 0
    out = capsys.readouterr().out
    assert "layout:      sun3d" in out and "frames:      3" in out
    assert "resolution:  8x6" in out and "fx=6.0000 fy=6.0000 cx=3.5000 cy=2.5000" in out
    assert "depth:       yes (1000 per metre)" in out and "GT poses:    yes" in out and "warnings:    none" in out


def test_json_override_and_options(tmp_path, capsys):
    root = make_sun3d(tmp_path / "frag")
    assert main([str(root), "--json", "--intrinsics", "16,16,7.5,5.5,16,12", "--option", "fps=10"]) == 0
    s = json.loads(capsys.readouterr().out)
    # an override for 16x12 applied to 8x6 images is rescaled (pixel-centre aware)
    assert s["intrinsics"] == {"fx": 8.0, "fy": 8.0, "cx": 3.5, "cy": 2.5, "width": 8, "height": 6}
    assert s["intrinsics_source"].startswith("override")
    assert s["first_timestamp"] == pytest.approx(0.7)          # frame 7 at 10 fps
    with pytest.raises(ConfigError, match="--option stride: not an option of layout 'sun3d'"):
        main([str(root), "--option", "stride=2"])


def test_decode_catches_truncated_image(tmp_path, capsys):
    folder = tmp_path / "imgs"
    write_color(folder / "a.png", color_image(0, 64, 48))
    data = write_color(folder / "b.png", color_image(1, 64, 48)).read_bytes()
    (folder / "b.png").write_bytes(data[: len(data) // 2])
    assert main([str(folder)]) == 0                              # the header is intact
    with pytest.raises(InputError, match="b.png: cannot decode colour image"):
        main([str(folder), "--decode"])
