"""Rendered scene shifts (``generate.force_weather``): night, heavy fog and rain change the images as they
should, deterministically; bad assignments are one-line errors; no force leaves the conditions as they were."""
import dataclasses

import numpy as np
import pytest

from bevbench.config import default_rig
from bevbench.errors import BevbenchError
from bevbench.render.conditions import SCENE_SHIFTS, conditions_for, parse_force_weather
from bevbench.render.renderer import Renderer
from bevbench.render.rig import build_rig
from bevbench.render.synthetic import synthetic_town

POSE = dict(x=40.0, y=1.5, yaw=0.0)


@pytest.fixture(scope="module")
def renderer():
    return Renderer(synthetic_town(), build_rig(default_rig()), texture_cache=None)


def _cond(scene: str | None, frame: int = 3):
    return conditions_for(0, "Town01", 1, frame, t_s=0.1 * frame, force=SCENE_SHIFTS[scene] if scene else None)


def _lut(renderer, name):
    return next(lut for lut in renderer.luts if lut.cam.name == name)


@pytest.mark.parametrize("bad, says", [
    (["sun_altitude=-30"], "unknown CARLA weather parameter 'sun_altitude'"),
    (["fog_density=thick"], "is not a number"),
    (["fog_density=nan"], "outside"),
    (["wetness=150"], "outside [0, 100]"),
    (["cloudiness"], "not a 'key=value'"),
    (["cloudiness=10,cloudiness=20"], "assigned twice"),
    ([3], "'key=value' strings"),
])
def test_bad_assignment_is_an_error_naming_the_key(bad, says):
    with pytest.raises(BevbenchError, match="generate.force_weather") as exc:
        conditions_for(0, "Town01", 0, 0, force=bad)
    assert says in str(exc.value)


def test_parse_and_no_force_is_the_seeded_draw():
    assert parse_force_weather(["sun_altitude_angle=-30,cloudiness=10"]) == {"sun_altitude_angle": -30.0, "cloudiness": 10.0}
    assert parse_force_weather("fog_density=80") == {"fog_density": 80.0}
    base = conditions_for(3, "Town01", 4, 17, t_s=12.0)
    assert conditions_for(3, "Town01", 4, 17, t_s=12.0, force=None) == base == conditions_for(3, "Town01", 4, 17, t_s=12.0, force=[])
    assert (base.night_gain, base.headlights, base.rain, base.frame_seed) == (1.0, 0.0, 0.0, 0)
    night, fog, rain = (_cond(s) for s in ("night", "heavy-fog", "rain"))
    assert night.sun_elevation == -30.0 and night.night_gain < 0.2 and night.headlights == 1.0 and night.cloudiness == 0.1
    assert fog.fog > 0.05 > 10 * base.fog and fog.cloudiness >= 0.9  # 95 % haze within 45 m
    assert rain.rain == 0.9 and rain.wetness == 0.9 and rain.cloudiness == 0.9 and rain.frame_seed != 0
    assert _cond("rain", 3).frame_seed != _cond("rain", 4).frame_seed


def test_night_is_dark_except_where_the_headlights_reach(renderer):
    clear, night = renderer.render(POSE, _cond(None)), renderer.render(POSE, _cond("night"))
    for cam in clear:
        assert night[cam].mean() < 0.45 * clear[cam].mean(), cam
    lit = _lut(renderer, "front").range_m < 15.0  # [H,W] the ground up to 15 m ahead of the front camera
    assert night["front"][lit].mean() > 0.5 * clear["front"][lit].mean()  # the beams light the road ahead
    assert night["front"][lit].mean() > 3.0 * night["rear"][_lut(renderer, "rear").range_m < 15.0].mean()  # nothing behind
    sky = _lut(renderer, "front").range_m > 1e6
    assert night["front"][sky].mean() < 30  # a dark sky
    unlit = renderer.render(POSE, dataclasses.replace(_cond("night"), headlights=0.0))
    assert night["front"][lit].mean() > 4 * unlit["front"][lit].mean()


def _detail(img, mask):
    """Mean absolute Laplacian of the grey image over ``mask`` [H,W]: local contrast (the vignette is smooth)."""
    import cv2

    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)  # [H,W]
    return float(np.abs(cv2.Laplacian(grey, cv2.CV_32F))[mask].mean())


def test_heavy_fog_removes_the_contrast_at_distance(renderer):
    clear, fog = renderer.render(POSE, _cond(None)), renderer.render(POSE, _cond("heavy-fog"))
    for cam in ("front", "left"):
        r = _lut(renderer, cam).range_m
        far = (r > 40.0) & (r < 150.0)  # [H,W] ground 40-150 m away
        near = r < 6.0
        assert _detail(fog[cam], far) < 0.4 * _detail(clear[cam], far), cam
        assert _detail(fog[cam], near) > 0.4 * _detail(clear[cam], near), cam  # near detail stays


def test_rain_draws_streaks_on_a_wet_road_deterministically(renderer):
    cond = _cond("rain")
    a, b = renderer.render(POSE, cond), renderer.render(POSE, cond)
    assert all(np.array_equal(a[k], b[k]) for k in a)  # the same frame: the same rain
    dry = renderer.render(POSE, dataclasses.replace(cond, rain=0.0))
    for cam in a:
        streak = (a[cam].astype(int) - (0.92 * dry[cam]).astype(int)).min(axis=2) > 25  # [H,W] RandomRain adds light
        assert 0.01 < streak.mean() < 0.3, cam
    other = renderer.render(POSE, _cond("rain", frame=4))
    assert not np.array_equal(other["front"], a["front"])  # another frame: other streaks
    assert not np.array_equal(a["front"], a["left"][:, ::-1])
    road = _lut(renderer, "front").range_m < 30.0
    no_wet = renderer.render(POSE, dataclasses.replace(cond, rain=0.0, wetness=0.0))
    assert np.abs(dry["front"][road].astype(int) - no_wet["front"][road].astype(int)).mean() > 5  # the wet road


def test_show_scenes_writes_the_figure(tmp_path):
    import cv2

    from bevbench.cli import main

    out = tmp_path / "scenes.png"
    assert main(["show-scenes", "--town", "Town02", "--preset", "smoke", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 4 * 100
    assert main(["show-scenes", "--town", "Nowhere", "--out", str(out)]) == 2


def test_force_applies_without_the_seeded_variation_too():
    c = conditions_for(0, "Town01", 0, 5, vary=False, force=SCENE_SHIFTS["night"])
    assert c.sun_elevation == -30.0 and c.headlights == 1.0 and c.exposure == 1.0 and c.frame_seed != 0
    assert conditions_for(0, "Town01", 0, 5, vary=False, force=[]) == conditions_for(0, "Town01", 0, 5, vary=False)
