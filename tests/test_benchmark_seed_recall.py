"""``benchmarks/seed_recall.py`` on the smoke world: the tables, clutter and ``--filter-gt``."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from _benchmarks import load_benchmark
from oyster.structures import Boxes

REPO = Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "configs" / "smoke.yaml")


def test_parse_labeler_keeps_the_commas_of_list_values():
    mod = load_benchmark("seed_recall")
    assert mod.parse_labeler("dbscan") == ("dbscan", {})
    assert mod.parse_labeler("pp_score:keep=ephemeral,region=[-80, 80,-40,40],k=50") == (
        "pp_score", {"keep": "ephemeral", "region": [-80, 80, -40, 40], "k": 50})


def test_clutter_share_by_hand():
    from oyster.structures import Region

    mod = load_benchmark("seed_recall")
    region = Region(0.0, 20.0, -10.0, 10.0)
    gt = Boxes.from_bev(np.array([[5.0, 0.0, 4.0, 2.0, 0.0]]))
    on_object = [5.2, 0.1, 4.0, 2.0, 0.0]
    background = [12.0, 5.0, 1.0, 1.0, 0.0]
    outside = [30.0, 0.0, 1.0, 1.0, 0.0]  # not in the region: not counted
    preds = {"log": [Boxes.from_bev(np.array([on_object, background, outside]))]}
    assert mod.clutter_share(preds, {"log": [gt]}, region) == 50.0
    # A frame without ground truth boxes: everything in it is background.
    empty = Boxes.from_bev(np.zeros((0, 5)))
    assert mod.clutter_share(preds, {"log": [empty]}, region) == 100.0
    assert mod.clutter_share(preds, {"log": [None]}, region) != mod.clutter_share(
        preds, {"log": [None]}, region)  # no frame scored: NaN


def test_main_prints_recall_clutter_and_the_filter_on_the_ground_truth(capsys):
    mod = load_benchmark("seed_recall")
    assert mod.main(["--config", SMOKE, "--labelers", "dbscan", "--filter-gt",
                     "--cuts", "0.7", "1.5"]) == 0
    out = capsys.readouterr().out
    row = re.search(r"^\| dbscan \| all \|(.*)\|$", out, re.M)
    assert row is not None
    cells = [c.strip() for c in row.group(1).split("|")]
    assert len(cells) == 9  # 4 recalls, 2 range recalls, boxes/frame, clutter %, s/frame
    assert all(0.0 <= float(c) <= 100.0 for c in cells[:5])
    assert cells[5] == "nan"  # the smoke region ends at 20 m: no 40-80 m ground truth
    assert 0.0 <= float(cells[7]) <= 100.0
    sizes = {m.group(1): int(m.group(2)) for m in re.finditer(
        r"^\| dbscan \| (all|moving|static) \| (\d+) \| ([0-9.]+|nan) \|", out, re.M)}
    # box sizes of the matched vehicles: the moving and the static ones make up all of them
    assert set(sizes) == {"all", "moving", "static"} and sizes["all"] > 0
    assert sizes["moving"] + sizes["static"] <= sizes["all"]
    shares = {float(m.group(1)): m.group(2) for m in
              re.finditer(r"^\| ([0-9.]+) \| (.*) \|$", out, re.M)}
    assert set(shares) == {0.7, 1.5}
    # A cut above every PP score (scores lie in [0, 1]) keeps every box.
    kept_all = re.match(r"100\.0 \((\d+)/(\d+)\)", shares[1.5])
    assert kept_all is not None and kept_all.group(1) == kept_all.group(2) != "0"
    parts = [re.match(r"([0-9.]+) \((\d+)/(\d+)\)", c.strip())
             for c in shares[0.7].split("|")]
    (_, kept, total), (moving, _, _), (static, _, _) = (m.groups() for m in parts)
    assert int(total) == int(kept_all.group(2)) and int(kept) <= int(total)
    # MODEST's cut keeps the moving objects rather than the static ones.
    assert float(moving) >= float(static)
