"""Scene shifts rendered by the generator (``generate.force_weather``, docs/robustness.md): the same frames at the
same poses as the clean dataset, under the forced conditions; a bad assignment fails before any rendering."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bevbench.config import resolve
from bevbench.data import format as fmt
from bevbench.data.generate import generate_dataset
from bevbench.errors import BevbenchError
from bevbench.render.conditions import SCENE_SHIFTS

ONE_ROUTE = {"generate.train": "Town02:00", "generate.val": "", "generate.test": "", "generate.frames_train": 4}


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("texcache")


def _generate(root, cache_dir, force=None):
    extra = {"generate.force_weather": ",".join(force)} if force else {}
    generate_dataset(resolve("smoke", ONE_ROUTE | extra), root, workers=1, progress=False, texture_cache=cache_dir)
    rdir = fmt.route_dir(root, "Town02", 0)
    images = np.stack([fmt.read_image(fmt.image_path(rdir, "front", k)) for k in range(4)])  # [4,H,W,3]
    return fmt.read_index(rdir), images, fmt.read_manifest(root)


def test_forced_night_and_fog_keep_the_frames_and_change_the_images(tmp_path, cache_dir):
    index, clean, _ = _generate(tmp_path / "clean", cache_dir)
    night_index, night, meta = _generate(tmp_path / "night", cache_dir, SCENE_SHIFTS["night"])
    fog_index, fog, _ = _generate(tmp_path / "fog", cache_dir, SCENE_SHIFTS["heavy-fog"])
    pd.testing.assert_frame_equal(index, night_index)  # same frames, same poses: robustness --scene compares them
    pd.testing.assert_frame_equal(index, fog_index)
    assert night.mean() < 0.5 * clean.mean()  # night: far darker
    # heavy fog: the upper half (far scene and sky) loses contrast
    top = slice(0, clean.shape[1] // 2)
    assert fog[:, top].std() < 0.7 * clean[:, top].std()
    assert "sun_altitude_angle=-30" in str(meta)  # the manifest's config says how the scene was rendered


def test_bad_force_weather_fails_before_rendering(tmp_path, cache_dir):
    with pytest.raises(BevbenchError, match="generate.force_weather"):
        _generate(tmp_path / "bad", cache_dir, ["sun_height=3"])
    assert not list((tmp_path / "bad").rglob("*.jpg"))
