"""The content region: a map with a background shell of large Gaussians is registered by its scene alone."""

import dataclasses

import torch

from siren_ns.bench.pairs import SUITES, make_registration_pair
from siren_ns.bench.synthetic import SceneConfig, make_scene, with_background_shell
from siren_ns.registration.content import ContentConfig, content_mask, with_features_of


def _scene(n=6_000):
    return make_scene(SceneConfig(n_gaussians=n))


def test_a_background_shell_is_cropped_away_and_the_scene_kept():
    scene = _scene()
    shelled = with_background_shell(scene, len(scene))
    mask, info = content_mask(shelled, ContentConfig())
    assert info["cropped"] and info["extent_ratio"] < ContentConfig().max_extent_ratio
    assert mask[: len(scene)].float().mean() > 0.8  # the box of the smaller half, cut at its 2 % ends
    assert not mask[len(scene):].any()
    assert info["kept"] == int(mask.sum()) and info["of"] == len(shelled)


def test_maps_without_a_shell_and_cropped_maps_are_registered_whole():
    scene = _scene()
    mask, info = content_mask(scene, ContentConfig())
    assert mask is None and not info["cropped"] and info["extent_ratio"] > 0.9
    # the generated pair nearest the bar (hard suite seed 5 of seeds 0–9: 0.86 and 0.89)
    pair = make_registration_pair(SUITES["hard"](5))
    for m in (pair.source, pair.target):
        mask, info = content_mask(m, ContentConfig())
        assert mask is None and info["extent_ratio"] > 0.8
    shelled = with_background_shell(scene, len(scene))
    inside, _ = content_mask(shelled, ContentConfig())
    again, info = content_mask(shelled.select(inside), ContentConfig())
    assert again is None and not info["cropped"]
    off, info = content_mask(shelled, ContentConfig(enabled=False))
    assert off is None and info == {"cropped": False, "why": "--content.no-enabled"}


def test_features_lifted_on_the_content_reach_the_gaussians_outside_from_their_nearest():
    scene = _scene(2_000)
    shelled = with_background_shell(scene.without_features(), len(scene))
    mask, _ = content_mask(shelled, ContentConfig())
    region = shelled.select(mask)
    feats = torch.nn.functional.normalize(torch.randn(len(region), 8), dim=-1).half()
    lifted = dataclasses.replace(region, features=feats, encoder="test", extra={"lifted": {"views": 3}})
    whole = with_features_of(shelled, lifted, mask)
    assert whole.encoder == "test" and whole.extra["lifted"] == {"views": 3} and len(whole) == len(shelled)
    assert torch.equal(whole.features[mask], feats)
    for i in torch.nonzero(~mask).squeeze(-1)[:5]:  # slow reference: the nearest content Gaussian by brute force
        j = (region.means.double() - shelled.means[i].double()).norm(dim=-1).argmin()
        assert torch.equal(whole.features[i], feats[j])
    assert torch.equal(whole.means, shelled.means)
