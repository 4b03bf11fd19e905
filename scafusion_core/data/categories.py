"""Class, camera and category names shared by the presets, the reader and the evaluator."""

#: The 10 nuScenes detection classes in BEVFusion's label order.
NUSCENES_CLASSES = ('car', 'truck', 'construction_vehicle', 'bus', 'trailer', 'barrier',
                    'motorcycle', 'bicycle', 'pedestrian', 'traffic_cone')
#: The paper's lunar classes.
LUNAR_CLASSES = ('meteor', 'platform')
#: nuScenes camera channels in BEVFusion's order.
NUSCENES_CAMERAS = ('CAM_FRONT', 'CAM_FRONT_RIGHT', 'CAM_FRONT_LEFT', 'CAM_BACK',
                    'CAM_BACK_LEFT', 'CAM_BACK_RIGHT')

# nuScenes category -> detection class (the devkit's ``category_to_detection_name``).

CATEGORY_TO_DETECTION = {
    'movable_object.barrier': 'barrier', 'vehicle.bicycle': 'bicycle',
    'vehicle.bus.bendy': 'bus', 'vehicle.bus.rigid': 'bus', 'vehicle.car': 'car',
    'vehicle.construction': 'construction_vehicle', 'vehicle.motorcycle': 'motorcycle',
    'human.pedestrian.adult': 'pedestrian', 'human.pedestrian.child': 'pedestrian',
    'human.pedestrian.construction_worker': 'pedestrian',
    'human.pedestrian.police_officer': 'pedestrian',
    'movable_object.trafficcone': 'traffic_cone', 'vehicle.trailer': 'trailer',
    'vehicle.truck': 'truck',
}

#: Speed (m/s) above which a predicted box counts as moving when its attribute is chosen.
MOVING_SPEED = 0.2

# mmdetection3d's ``NuScenesDataset.DefaultAttribute`` (used when the speed rule is silent).
_NUSCENES_DEFAULT_ATTRIBUTE = {
    'car': 'vehicle.parked', 'pedestrian': 'pedestrian.moving', 'trailer': 'vehicle.parked',
    'truck': 'vehicle.parked', 'bus': 'vehicle.moving', 'motorcycle': 'cycle.without_rider',
    'construction_vehicle': 'vehicle.parked', 'bicycle': 'cycle.without_rider',
    'barrier': '', 'traffic_cone': '',
}
_VEHICLES = ('car', 'construction_vehicle', 'bus', 'truck', 'trailer')


def default_attribute(name: str, speed: float) -> str:
    """Attribute of a predicted box from its class and BEV speed (mmdet3d's rule).

    nuScenes classes follow mmdetection3d's ``output_to_nusc_box`` convention; any other class
    gets the Bag2nuS attributes ``<class>.moving`` / ``<class>.static``.
    """
    moving = float(speed) > MOVING_SPEED
    if name not in _NUSCENES_DEFAULT_ATTRIBUTE:
        return f'{name}.moving' if moving else f'{name}.static'
    if moving:
        if name in _VEHICLES:
            return 'vehicle.moving'
        if name in ('bicycle', 'motorcycle'):
            return 'cycle.with_rider'
    else:
        if name == 'pedestrian':
            return 'pedestrian.standing'
        if name == 'bus':
            return 'vehicle.stopped'
    return _NUSCENES_DEFAULT_ATTRIBUTE[name]


#: Lunar classes whose box heading is only defined up to pi: a rock has no front and a platform
#: is a rectangle, so the simulator's yaw (length along the long axis) is ambiguous by 180 deg.
#: Evaluate them like the devkit's barrier (``--yaw-period-pi``).
YAW_PERIOD_PI_CLASSES = ('meteor', 'platform')
