"""Default attributes of predicted boxes (mmdet3d's rule; Bag2nuS classes)."""
from scafusion_core.data.categories import default_attribute


def test_nuscenes_attributes_follow_speed():
    assert default_attribute('car', 3.0) == 'vehicle.moving'
    assert default_attribute('car', 0.0) == 'vehicle.parked'
    assert default_attribute('bus', 0.0) == 'vehicle.stopped'
    assert default_attribute('pedestrian', 0.0) == 'pedestrian.standing'
    assert default_attribute('pedestrian', 1.0) == 'pedestrian.moving'
    assert default_attribute('bicycle', 1.0) == 'cycle.with_rider'
    assert default_attribute('bicycle', 0.1) == 'cycle.without_rider'
    assert default_attribute('barrier', 0.0) == ''


def test_custom_classes_use_the_bag2nus_attributes():
    assert default_attribute('meteor', 0.0) == 'meteor.static'
    assert default_attribute('platform', 0.5) == 'platform.moving'
