"""The training world's realism: collected assets, photo-like lighting, the camera's effects, clutter
and untextured CAD (synth/world.py). Assets are made here in a temporary folder: no test needs
`make assets`."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from genflow_cli.errors import InputError
from genflow_cli.render import Light, Lighting, Material, get_renderer
from genflow_cli.synth import assets
from genflow_cli.synth.cutouts import paste_cutouts
from genflow_cli.synth.samples import SampleGenerator
from genflow_cli.synth.sensor import SensorEffects, with_camera_effects
from genflow_cli.synth.textures import background_image
from genflow_cli.synth.world import World

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import collect_assets  # noqa: E402

MAGENTA = (200, 30, 220)
CYAN = (20, 230, 230)


def cyan_cutout(folder: Path, hidden_bgr: tuple[int, int, int] = (0, 0, 0)) -> None:
    """A cyan disc on transparency (BGRA), as collect_assets writes cut-outs; the transparent pixels
    carry the colour `hidden_bgr`."""
    (folder / "cutouts").mkdir(exist_ok=True)
    disc = np.zeros((60, 60, 4), np.uint8)
    disc[..., :3] = hidden_bgr
    cv2.circle(disc, (30, 30), 25, (*CYAN[::-1], 255), -1)
    cv2.imwrite(str(folder / "cutouts" / "00000.png"), disc)


@pytest.fixture
def asset_dir(tmp_path, monkeypatch):
    """A tiny asset folder: one magenta photo, one texture, one vertex-coloured box mesh."""
    rng = np.random.default_rng(0)
    (tmp_path / "photos").mkdir()
    (tmp_path / "textures").mkdir()
    (tmp_path / "meshes").mkdir()
    photo = np.clip(np.array(MAGENTA[::-1], np.float64) + rng.normal(0, 10, (300, 400, 3)), 0, 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "photos" / "00000.jpg"), photo)
    cv2.imwrite(str(tmp_path / "textures" / "00000.jpg"), photo[:, ::-1])
    box = trimesh.creation.box((60.0, 40.0, 30.0))
    box.visual.vertex_colors = np.tile([10, 200, 10, 255], (len(box.vertices), 1))
    box.export(tmp_path / "meshes" / "00000.ply")
    monkeypatch.setenv(assets.ASSETS_ENV, str(tmp_path))
    assets.asset_files.cache_clear()
    yield tmp_path
    assets.asset_files.cache_clear()


def test_world_without_parses_features_and_rejects_unknown_ones():
    world = World.without("photos, grey-cad")
    assert not world.photos and world.grey_cad == 0.0 and world.lighting and world.clutter
    assert World.without("") == World()
    with pytest.raises(InputError, match="features are"):
        World.without("photos,sparkle")


def test_missing_asset_folder_leaves_the_procedural_world(tmp_path, monkeypatch):
    monkeypatch.setenv(assets.ASSETS_ENV, str(tmp_path / "nothing-here"))
    assets.asset_files.cache_clear()
    try:
        assert assets.asset_files("photos") == ()
        assert assets.random_asset_image(np.random.default_rng(0), "photos") is None
        image = background_image(np.random.default_rng(0), 64, 48, photos=True)
        assert image.shape == (48, 64, 3)
    finally:
        assets.asset_files.cache_clear()


def test_backgrounds_come_from_collected_photos(asset_dir):
    """With photos on, most backgrounds are crops of the collected photo (magenta here)."""
    magenta = 0
    for seed in range(12):
        image = background_image(np.random.default_rng(seed), 80, 60, photos=True).reshape(-1, 3).mean(0)
        magenta += bool(np.abs(image - MAGENTA).max() < 40)
    assert magenta >= 5  # 0.85 photographic x 0.75 from the assets, of 12


def test_household_meshes_join_the_pool_and_grey_cad_renders_grey(asset_dir):
    generator = SampleGenerator(n_procedural=3, seed=0, crop_size=64, world=World(grey_cad=1.0))
    assert len(generator.objects) == 4
    box = generator.objects[3]
    assert 40.0 <= box.diameter <= 300.0  # scaled to a random size
    assert np.allclose(box.colors[:, 1], 200 / 255, atol=0.02)  # its own vertex colours
    grey = generator.rendered_model(0, np.random.default_rng(0))
    assert grey.texture is None and np.ptp(grey.colors) == 0
    sample = generator.sample(np.random.default_rng(1))
    shown = sample.render_rgb[sample.render_mask].astype(int)
    assert len(shown) and (np.ptp(shown, axis=1) <= 1).all()  # R = G = B: the grey copy
    assert sample.rgb[sample.mask_visib].astype(int).std(0).max() > 5  # the photo side is textured


def test_clutter_fills_the_scene():
    clutter = SampleGenerator(n_procedural=6, seed=0, world=replace(World.procedural(), clutter=True))
    plain = SampleGenerator(n_procedural=6, seed=0)
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    n_clutter = [len(clutter.stage(rng_a).scene.placements) for _ in range(6)]
    n_plain = [len(plain.stage(rng_b).scene.placements) for _ in range(6)]
    assert min(n_clutter) >= 5 and max(n_plain) <= 5


def _sphere_on_floor():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=40.0)
    from genflow_cli.io.meshes import ObjectModel

    def model(mesh, color):
        v = np.asarray(mesh.vertices, np.float32)
        return ObjectModel(1, Path("m"), v, np.asarray(mesh.faces, np.int32), np.asarray(mesh.vertex_normals, np.float32),
                           np.tile(np.asarray(color, np.float32), (len(v), 1)), diameter=80.0)

    floor = trimesh.Trimesh([[-400, -400, 0], [400, -400, 0], [400, 400, 0], [-400, 400, 0]], [[0, 1, 2], [0, 2, 3]])
    return model(sphere, (0.5, 0.3, 0.2)), model(floor, (0.6, 0.6, 0.6))


def test_photo_lighting_casts_shadows_and_highlights_and_keeps_geometry():
    sphere, floor = _sphere_on_floor()
    renderer = get_renderer()
    # camera 600 mm above the floor looking straight down (world z up -> camera z down)
    camera = np.diag([1.0, -1.0, -1.0, 1.0])
    camera[2, 3] = 600.0
    sphere_pose = camera.copy()
    sphere_pose[:3, 3] = camera[:3, :3] @ np.array([0.0, 0.0, 40.0]) + camera[:3, 3]
    poses = np.stack([sphere_pose, camera])
    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    travel = camera[:3, :3] @ np.array([-1.0, 0.0, -1.0]) / np.sqrt(2)  # from +x, 45 degrees up
    lit = Lighting((tuple(travel),), ((1.0, 1.0, 1.0),), (0.2, 0.2, 0.2), shadows=True)

    def shot(lighting, materials):
        return renderer.render_scene([sphere, floor], poses, K, 320, 240, lighting=lighting, materials=materials,
                                     casters=np.array([True, False]))

    matte = [Material(0.9), Material(0.9)]
    shadowed = shot(lit, matte)
    unshadowed = shot(replace(lit, shadows=False), matte)
    plain = renderer.render_scene([sphere, floor], poses, K, 320, 240, Light())
    assert np.array_equal(shadowed.instance, plain.instance) and np.allclose(shadowed.depth, plain.depth)
    # the shadow falls on the floor away from the light (-x: image left of the sphere)
    floor_px = shadowed.instance == 1
    lum_s = shadowed.rgb.astype(float).mean(2)
    lum_u = unshadowed.rgb.astype(float).mean(2)
    band = floor_px.copy()
    band[:, 160 - 40:] = False
    band[:110] = False
    band[130:] = False
    assert band.sum() > 50 and (lum_u[band] - lum_s[band]).mean() > 20
    right = floor_px.copy()
    right[:, :200] = False
    assert np.abs(lum_u[right] - lum_s[right]).max() < 2  # no shadow towards the light
    glossy = shot(replace(lit, shadows=False), [Material(0.15), Material(0.9)])
    on_sphere = glossy.instance == 0
    assert glossy.rgb[on_sphere].max() > unshadowed.rgb[on_sphere].max() + 30


def test_camera_effects_vignette_and_jpeg():
    flat = np.full((120, 160, 3), 160, np.uint8)
    only_vignette = replace(SensorEffects(), blur_prob=0, motion_blur_prob=0, jitter_prob=0, noise_prob=0,
                            vignette_prob=1.0, vignette_strength=(0.4, 0.4))
    out = only_vignette.apply_rgb(np.random.default_rng(0), flat).astype(float)
    assert out[60, 80].mean() > 155 and out[0, 0].mean() < 110
    # a window of a bigger image gets that image's vignette, not its own
    window = only_vignette.apply_rgb(np.random.default_rng(0), flat[:60, :80], (0, 0), (160, 120)).astype(float)
    assert np.allclose(window, out[:60, :80], atol=1)
    camera = with_camera_effects(SensorEffects())
    assert camera.jpeg_prob > 0 and SensorEffects().jpeg_prob == 0
    jpeg_only = replace(SensorEffects(), blur_prob=0, motion_blur_prob=0, jitter_prob=0, noise_prob=0,
                        jpeg_prob=1.0, jpeg_quality=(20, 20))
    pattern = np.random.default_rng(1).integers(0, 255, (64, 64, 3)).astype(np.uint8)
    assert np.abs(jpeg_only.apply_rgb(np.random.default_rng(0), pattern).astype(int) - pattern).mean() > 10


def test_cutouts_are_pasted_around_the_target_and_over_it_only_as_occluders(tmp_path, monkeypatch):
    """Behind the target a cut-out covers only what is not the target; one in front takes the
    target's pixels (instance -1) and comes nearer than it; far from the target nothing changes."""
    cyan_cutout(tmp_path)
    monkeypatch.setenv(assets.ASSETS_ENV, str(tmp_path))
    assets.asset_files.cache_clear()
    try:
        covered, occluded = 0, 0
        for seed in range(12):
            rgb = np.full((200, 200, 3), 90, np.uint8)
            depth = np.full((200, 200), 900.0, np.float32)
            instance = np.full((200, 200), -1, np.int16)
            instance[80:120, 80:120], depth[80:120, 80:120] = 0, 500.0
            before_rgb, target = rgb.copy(), instance == 0
            paste_cutouts(np.random.default_rng(seed), rgb, depth, instance, 0)
            cyan = np.abs(rgb.astype(int) - CYAN).max(-1) < 80  # lit by a random gain and tint
            covered += int(cyan.sum() > 0)
            hidden = target & (instance != 0)
            occluded += int(hidden.sum() > 0)
            assert not (cyan & (instance == 0)).any()  # no cut-out pixel is still the target
            assert ((depth[hidden] >= 0.7 * 500.0) & (depth[hidden] < 500.0)).all()  # an occluder is nearer than the target
            assert (rgb[:20, :20] == before_rgb[:20, :20]).all()  # the corner: far from the target
        assert covered >= 10 and 2 <= occluded <= 10  # in front about half the time
    finally:
        assets.asset_files.cache_clear()


def test_the_colour_of_a_cutouts_transparent_pixels_never_shows(tmp_path, monkeypatch):
    """Resized and turned, the outline's pixels mix the cut-out's colour with what lies behind it,
    not with the colour its transparent pixels happen to hold (here red, in no pasted pixel)."""
    cyan_cutout(tmp_path, hidden_bgr=(0, 0, 255))
    monkeypatch.setenv(assets.ASSETS_ENV, str(tmp_path))
    assets.asset_files.cache_clear()
    try:
        for seed in range(6):
            rgb = np.full((200, 200, 3), 90, np.uint8)
            instance = np.full((200, 200), -1, np.int16)
            instance[80:120, 80:120] = 0
            paste_cutouts(np.random.default_rng(seed), rgb, np.full((200, 200), 900.0, np.float32), instance, 0)
            assert (rgb != 90).any()
            assert rgb[..., 0].max() <= 90  # red: the grey's 90 and the cyan's 20 (lit up to 1.3x) only
    finally:
        assets.asset_files.cache_clear()


def test_a_world_with_cutouts_shows_them_and_the_procedural_world_is_unchanged(asset_dir):
    cyan_cutout(asset_dir)
    assets.asset_files.cache_clear()
    world = replace(World.procedural(), cutouts=True)
    shown = sum(int((np.abs(SampleGenerator(n_procedural=3, seed=0, sensor=None, world=world).sample(
        np.random.default_rng(seed)).rgb.astype(int) - CYAN).max(-1) < 80).sum() > 20) for seed in range(4))
    assert shown >= 2
    procedural = SampleGenerator(n_procedural=3, seed=0, sensor=None).sample(np.random.default_rng(0))
    assets.asset_files.cache_clear()
    (asset_dir / "cutouts" / "00000.png").unlink()
    without = SampleGenerator(n_procedural=3, seed=0, sensor=None).sample(np.random.default_rng(0))
    assert (procedural.rgb == without.rgb).all()  # the feature off draws nothing: validation sets stay as they were


def test_only_photographs_of_things_are_taken_as_cutouts():
    rng = np.random.default_rng(0)
    photo = np.zeros((80, 80, 4), np.uint8)
    photo[..., :3] = rng.integers(0, 255, (80, 80, 3))
    cv2.circle(photo, (40, 40), 35, (0, 0, 0, 255), -1)
    photo[..., :3] = rng.integers(0, 255, (80, 80, 3))  # many colours inside the disc
    drawing = photo.copy()
    drawing[..., :3] = (40, 200, 90)
    assert collect_assets.is_photo_cutout(photo)
    assert not collect_assets.is_photo_cutout(drawing)  # one flat colour
    assert not collect_assets.is_photo_cutout(photo[..., :3])  # no transparency
    assert not collect_assets.is_photo_cutout(photo[:30, :30])  # too small


def test_licence_of_takes_the_last_matching_paragraph():
    rules = [(["*"], "GPL-2+"), (["abstract/Elephants.jpg"], "CC-BY-SA-4.0"), (["Scopia/*"], "CC-BY-3.0")]
    assert collect_assets.licence_of(rules, "/usr/share/backgrounds/mate/abstract/Elephants.jpg") == "CC-BY-SA-4.0"
    assert collect_assets.licence_of(rules, "/usr/share/backgrounds/mate/nature/Dune.jpg") == "GPL-2+"
    assert collect_assets.licence_of(rules, "scopia/wardrobe1/wardrobe1.obj") == "CC-BY-3.0"
    assert collect_assets.licence_of([], "x") == "see the package's copyright file"
    lomiri = [(["16.04/Bridge_by_Sander_Klootwijk.jpg"], "CC-BY-SA-4.0"), (["debian/*"], "Expat")]  # source-tree places
    assert collect_assets.licence_of(lomiri, "/usr/share/backgrounds/Bridge_by_Sander_Klootwijk.jpg") == "CC-BY-SA-4.0"
    assert collect_assets.licence_of(lomiri, "/usr/share/backgrounds/other.jpg") == "see the package's copyright file"


def test_masked_samples_are_blanked_outside_a_mask_a_few_pixels_off_the_visible_one():
    """`masked`: the observed crop black outside a detector-like mask (within a few pixels of the
    visible one, not on it); without the feature the clutter around the target stays."""
    from genflow_cli.geometry.camera import grown

    masked = SampleGenerator(n_procedural=4, seed=0, world=replace(World.procedural(), masked=1.0))
    plain = SampleGenerator(n_procedural=4, seed=0)
    off_edge = 0
    for seed in range(4):
        sample = masked.sample(np.random.default_rng(seed))
        shown = sample.rgb.any(-1)
        scale = 8  # the crop's pixels per image pixel are at most about this
        assert not (shown & ~grown(sample.mask_visib, 3 * scale + 1)).any()  # nothing far outside
        assert (shown & sample.mask_visib).sum() >= 0.5 * sample.mask_visib.sum()  # most of the object kept
        off_edge += int((shown != sample.mask_visib).sum() > 0.02 * sample.mask_visib.sum())
        outside = plain.sample(np.random.default_rng(seed))
        assert outside.rgb[~grown(outside.mask_visib, 3 * scale + 1)].any()  # the unmasked crop shows its surroundings
    assert off_edge >= 2  # the blank edge is not the true outline
    assert World.without("masked").masked == 0.0 and World.procedural().masked == 0.0


def test_without_mask_error_the_masked_samples_are_blanked_outside_the_visible_mask_itself():
    exact = SampleGenerator(n_procedural=4, seed=0, world=replace(World.procedural(), masked=1.0, mask_error=False))
    for seed in range(3):
        sample = exact.sample(np.random.default_rng(seed))
        shown = sample.rgb.any(-1)
        assert not (shown & ~sample.mask_visib).any()  # black outside the visible mask
        assert (shown & sample.mask_visib).sum() >= 0.98 * sample.mask_visib.sum()  # (a few texels are black)
    assert World.without("mask-error").masked > 0 and not World.without("mask-error").mask_error


def test_with_a_mask_band_the_masked_samples_show_the_target_whole_and_a_ring_of_its_surroundings():
    """`mask_band_px`: the detector-like mask grown by the band before the blanking, as the refiner
    blanks a detection's crop for a network trained so: a mask up to 3 px too small hides nothing of
    the target at a band of 4, and what is shown reaches beyond its outline."""

    banded = SampleGenerator(n_procedural=4, seed=0, world=replace(World.procedural(), masked=1.0, mask_band_px=4))
    tight = SampleGenerator(n_procedural=4, seed=0, world=replace(World.procedural(), masked=1.0))
    for seed in range(4):
        sample, other = banded.sample(np.random.default_rng(seed)), tight.sample(np.random.default_rng(seed))
        shown = sample.rgb.any(-1)
        assert (shown & sample.mask_visib).sum() >= 0.98 * sample.mask_visib.sum()  # (a few texels are black)
        assert shown.sum() > other.rgb.any(-1).sum()
        assert (shown & ~sample.mask_visib).sum() > 0.05 * sample.mask_visib.sum()
