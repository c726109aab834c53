from pathlib import Path

from nmp.contract.scene import load_gt, load_scene
from nmp.maps.gt import GtRasterizer
from nmp.maps.world import World
from nmp.sim.dataset import write_scene
from nmp.sim.example import example_drive, straight_road

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "straight-road"


def test_committed_example_is_a_valid_scene():
    loaded = load_scene(EXAMPLE / "scene.json")
    scene = loaded.scene
    assert scene.synthetic and scene.map_id == "example-straight" and len(scene.frames) == 12
    assert len(scene.cameras) == 6
    world = World.load(EXAMPLE / "world.json")
    gt = GtRasterizer(world)
    frame = scene.frames[3]
    # world.json stores millimetres, so a pixel on a rounding edge may flip: compare per class by IoU.
    saved, again = load_gt(loaded.gt_path(frame)), gt(frame.pose(), scene.gt_bev())
    for c in range(3):
        assert (saved[c] & again[c]).sum() / (saved[c] | again[c]).sum() > 0.98
    # The drive crosses the map origin: negative coordinates and several prior tiles.
    xs = [f.pose().x for f in scene.frames]
    assert min(xs) < 0 < max(xs)
    size = sum(p.stat().st_size for p in EXAMPLE.rglob("*") if p.is_file())
    assert size < 5_000_000


def test_write_scene_roundtrip(tmp_path):
    world = straight_road()
    scene = write_scene(tmp_path, world, example_drive(2), scene_id="t", weather="night-rain", height=64, width=176)
    loaded = load_scene(tmp_path / "scene.json")
    assert loaded.scene == scene and all(f.weather == "night-rain" for f in scene.frames)
    assert loaded.scene.frames[1].timestamp - loaded.scene.frames[0].timestamp == 0.5
