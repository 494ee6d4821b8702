"""The config values README.md states, read from its text and checked against ``resolve()``: the presets table
(frames, BEV grid, steps, batch, epochs, variant, lane weight, the paper's CVT), the splits, the label widths, the
driver's speed, the traffic variant. A README statement this test cannot find any more fails too: change the
README and this test together."""
import re
from pathlib import Path

import pytest

from bevbench.config import resolve

README = Path(__file__).resolve().parents[1] / "README.md"
TEXT = README.read_text()


def _num(text: str) -> float:
    return float(text.replace(",", ""))


def find(pattern: str, text: str = TEXT) -> re.Match:
    m = re.search(pattern, text)
    assert m, f"README.md no longer says /{pattern}/: update the README and tests/test_readme.py together"
    return m


def value(cfg, *keys: str):
    """The first of the dotted ``keys`` the config has (a CVT key, flat ``model.cvt_taps`` or in the model's own
    section ``model.cvt.taps``)."""
    flat = cfg.flat()
    found = [flat[k] for k in keys if k in flat]
    assert found, f"none of {keys} in the config"
    return found[0]


def preset_rows() -> dict[str, tuple[str, str]]:
    """The README's presets table: preset name -> (data cell, training cell)."""
    table = TEXT[find(r"\| preset \| for \| data \| training \|").end():].split("\n\n")[0]
    rows = {}
    for line in table.splitlines():
        m = re.match(r"\| `(\w+)` \| [^|]* \| ([^|]*) \| ([^|]*) \|$", line)
        if m:
            rows[m.group(1)] = (m.group(2), m.group(3))
    return rows


@pytest.mark.parametrize("preset", ["smoke", "quick", "paper"])
def test_presets_table_matches_the_config(preset):
    rows = preset_rows()
    assert preset in rows, f"no `{preset}` row in README.md's presets table: {sorted(rows)}"
    data, training = rows[preset]
    cfg = resolve(preset)
    g, t = cfg.generate, cfg.train
    checked = []
    if m := re.search(r"([\d,]+) / ([\d,]+) / ([\d,]+) frames", data):
        assert [_num(v) for v in m.groups()] == [g.frames_train, g.frames_val, g.frames_test], data
        checked.append("frames")
    elif m := re.search(r"([\d,]+) frames", data):
        assert _num(m.group(1)) == g.frames_train + g.frames_val + g.frames_test, data
        checked.append("frames")
    if m := re.search(r"(\d+) x (\d+) BEV( at ([\d.]+) m)?", data):
        assert (int(m.group(1)), int(m.group(2))) == (cfg.bev.height, cfg.bev.width), data
        if m.group(4):
            assert float(m.group(4)) == cfg.bev.resolution, data
        checked.append("bev")
    if m := re.search(r"(\d+) steps", training):
        assert int(m.group(1)) == t.max_steps, training
        checked.append("steps")
    if m := re.search(r"(\d+) epochs", training):
        assert int(m.group(1)) == t.epochs and t.max_steps == -1, training  # epochs bound the run, not steps
        checked.append("epochs")
    if m := re.search(r"batch (\d+)", training):
        assert int(m.group(1)) == cfg.loader.batch_size, training
    if m := re.search(r"the `(\w+)` CVT variant", training):
        assert m.group(1) == cfg.model.variant, training
    if m := re.search(r"lane positives weighted (\d+)", training):
        lane = cfg.bev.channels.index("lane")
        assert float(m.group(1)) == t.pos_weights[lane], training
        assert all(w == 1.0 for i, w in enumerate(t.pos_weights) if i != lane), t.pos_weights  # lane only
        checked.append("lane weight")
    else:
        assert all(w == 1.0 for w in t.pos_weights), f"README's {preset} row states no positive weights: {t.pos_weights}"
    if m := re.search(r"(\d+) x (\d+) images", training):  # the CVT's input: the loader's size unless it resizes
        size = (value(cfg, "model.cvt.image_width", "model.cvt_image_width") or cfg.loader.image_width,
                value(cfg, "model.cvt.image_height", "model.cvt_image_height") or cfg.loader.image_height)
        assert (int(m.group(1)), int(m.group(2))) == size, training
    if m := re.search(r"(\d+)-(\d+)-(\d+) decoder", training):
        assert [int(v) for v in m.groups()] == list(value(cfg, "model.cvt.decoder_channels", "model.decoder_channels")), training
    if m := re.search(r"backbone `(\w+)` with ImageNet weights|`(\w+)` with ImageNet weights", training):
        assert (m.group(1) or m.group(2)) == cfg.model.backbone and cfg.model.pretrained == "imagenet", training
        checked.append("weights")
    else:
        assert cfg.model.pretrained == "none", f"README's {preset} row names no weights: {cfg.model.pretrained}"
    assert {"frames", "bev"} <= set(checked) and {"steps", "epochs"} & set(checked), (preset, checked)


def test_quick_row_states_the_lane_weight():
    assert "lane positives weighted" in preset_rows()["quick"][1]


def test_splits_labels_and_driver():
    paper = resolve("paper")
    m = find(r"Models train on \*\*(Town\d+)\*\* routes (\d+)-(\d+), validate on route (\d+) and are tested on the unseen "
             r"\*\*(Town\d+)\*\*\s+\((\d+) routes\)")
    town, a, b, val, test_town, n = m.groups()
    for split in (paper.generate, paper.loader):
        assert split.train == f"{town}:{a}-{b}" and split.val == f"{town}:{val}", split
        assert split.test == f"{test_town}:00-{int(n) - 1:02d}", split
    m = find(r"lane markings ([\d.]+) m wide, the route as a ([\d.]+) m band along the next (\d+) m")
    assert [float(v) for v in m.groups()] == [paper.bev.lane_width_m, paper.bev.route_width_m, paper.bev.route_ahead_m]
    assert paper.bev.labels == "study" and paper.generate.driver == "study"
    assert float(find(r"pure pursuit at ([\d.]+) m/s").group(1)) == paper.drive.speed_mps
    assert float(find(r"at the generator's ([\d.]+) s tick").group(1)) == paper.generate.tick_s


def test_quick_demo_frames_and_traffic_variant():
    quick = resolve("quick")
    g = quick.generate
    assert _num(find(r"about \d+ minutes to generate ([\d,]+) frames").group(1)) == g.frames_train + g.frames_val + g.frames_test
    assert int(find(r"lift-focal-4cam`, (\d+)\s+steps each").group(1)) == quick.train.max_steps
    m = find(r"--set generate.variant=traffic [^#\n]*# (\d+) vehicles \+ (\d+) pedestrians per km, (\d+) channels")
    traffic = resolve("quick", {"generate.variant": "traffic"})
    assert (float(m.group(1)), float(m.group(2)), int(m.group(3))) == (
        traffic.generate.vehicles_per_km, traffic.generate.pedestrians_per_km, len(traffic.bev.channels))
