import pytest
from pydantic import ValidationError

from kept_lib.synthetic.config import SyntheticWorldConfig


def test_presets_have_the_advertised_sizes():
    demo = SyntheticWorldConfig.demo()
    assert (demo.n_scenes, demo.scene_keyframes, demo.render_images) == (40, 40, True)
    big = SyntheticWorldConfig.trainval_metadata()
    assert (big.n_scenes, big.n_scenes - big.n_val_scenes, big.n_val_scenes) == (850, 700, 150)
    assert not big.render_images


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"n_scenes": 4, "n_val_scenes": 4}, "n_val_scenes"),
        ({"scene_keyframes": 1}, "scene_keyframes"),
        ({"image_width": 8}, "image_width"),
        ({"jpeg_quality": 100}, "jpeg_quality"),
        ({"version": "../up"}, "version"),
        ({"rain_fraction": 1.5}, "rain_fraction"),
        ({"unknown_knob": 1}, "unknown_knob"),
    ],
)
def test_bad_values_name_the_field(kwargs, field):
    with pytest.raises(ValidationError, match=field):
        SyntheticWorldConfig(**kwargs)


def test_config_module_imports_nothing_heavy():
    import subprocess
    import sys

    code = ("import sys; import kept_lib.synthetic.config, kept_lib.dataset.config; "
            "print(any(m in sys.modules for m in ('numpy', 'PIL', 'nuscenes', 'torch')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
