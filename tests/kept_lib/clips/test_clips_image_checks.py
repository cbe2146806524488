"""The per-file image check (the skip / fail policy through extract_clips: test_clips_bad_input.py)."""

from __future__ import annotations

from kept_lib.clips.image_checks import image_problem


def test_decode_mode_catches_a_jpeg_with_markers_but_a_broken_body(tmp_path):
    from nuscenes_fixture import tiny_jpeg

    good = tiny_jpeg()
    p = tmp_path / "x.jpg"
    p.write_bytes(good[:4] + b"\x00" * (len(good) - 6) + good[-2:])  # SOI ... EOI, garbage between
    assert image_problem(str(p), "header") is None  # the cheap check cannot see inside
    assert "does not decode" in image_problem(str(p), "decode")
    p.write_bytes(good)
    assert image_problem(str(p), "header") is None and image_problem(str(p), "decode") is None
