"""Boulder fields: denser rocks beside the path, and no change to scenes recorded without."""
import numpy as np

from scafusion_core.sim.objects import ObjectConfig
from scafusion_core.sim.scene import Scene, SceneConfig


def _rocks(scene):
    return np.array([o.center[:2] for o in scene.objects if o.cls == 'meteor'])


def test_boulder_fields_add_rocks_near_the_path_only_when_asked():
    plain = Scene(3, 4.0)
    again = Scene(3, 4.0, SceneConfig(objects=ObjectConfig(boulder_fields=0)))
    dense = Scene(3, 4.0, SceneConfig(objects=ObjectConfig(boulder_fields=3)))
    a, b, c = _rocks(plain), _rocks(again), _rocks(dense)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(c[:len(a)], a)        # the uniform field comes first
    extra = c[len(a):]
    assert len(extra) > 20
    path = dense.rover.pose(np.linspace(0, 4.0, 41))[1][:, :2]
    d = np.min(np.linalg.norm(extra[:, None] - path[None], axis=-1), axis=1)
    cfg = ObjectConfig()
    far = cfg.boulder_offset[1] + (1 + cfg.boulder_annulus) * cfg.boulder_crater_radius[1]
    assert (d >= cfg.path_clear).all() and (d <= far + 1.0).all()
    assert dense.params()['boulder_fields'] == 3


def test_path_clear_brings_rocks_closer_to_the_path():
    wide = Scene(3, 12.0, SceneConfig(objects=ObjectConfig(boulder_fields=3)))
    narrow = Scene(3, 12.0, SceneConfig(objects=ObjectConfig(boulder_fields=3, path_clear=1.0)))
    path = narrow.rover.pose(np.linspace(0, 12.0, 121))[1][:, :2]

    def gap(scene):
        rocks = _rocks(scene)
        return np.min(np.linalg.norm(rocks[:, None] - path[None], axis=-1), axis=1)
    assert gap(wide).min() >= 3.0
    assert 1.0 <= gap(narrow).min() < 3.0
    assert narrow.params()['path_clear_m'] == 1.0 and wide.params()['path_clear_m'] == 3.0
