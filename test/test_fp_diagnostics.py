"""tools/fp_diagnostics.py: the point count in a grown yawed box and the circle NMS."""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..', 'tools'))
import fp_diagnostics as fpd  # noqa: E402


def test_points_in_grown_box_follows_yaw_and_margin():
    # a 2 x 0.4 x 1 box along +y (yaw pi/2) at (5, 0, 0)
    pts = np.array([[5.0, 0.9, 0.0],     # inside: along the box's length
                    [5.9, 0.0, 0.0],     # 0.7 m beyond the 0.2 m half-width
                    [5.0, 0.0, 0.45],    # inside, near the top
                    [5.0, 0.0, 0.6]])    # 0.1 m above the top
    centre, lwh, yaw = np.array([5.0, 0.0, 0.0]), (2.0, 0.4, 1.0), np.pi / 2
    assert fpd.points_in_grown_box(pts, centre, lwh, yaw, 0.0) == 2
    assert fpd.points_in_grown_box(pts, centre, lwh, yaw, 0.15) == 3
    assert fpd.points_in_grown_box(pts, centre, lwh, yaw, 0.75) == 4
    # along x instead: (5.9, 0) is inside and (5, 0.9) outside
    assert fpd.points_in_grown_box(pts, centre, lwh, 0.0, 0.0) == 2


def test_circle_nms_keeps_the_best_of_each_cluster_per_class():
    def pred(x, score, cls='meteor'):
        return {'translation': [x, 0.0, 0.0], 'detection_score': score, 'detection_name': cls}
    res = {'results': {'a': [pred(0.0, 0.5), pred(0.3, 0.9), pred(2.0, 0.4),
                             pred(0.1, 0.8, 'platform'), pred(0.2, 0.7, 'rover')]}}
    dropped = fpd.circle_nms(res, {'meteor': 0.5, 'platform': 0.5})
    assert dropped == {'meteor': 1, 'platform': 0}
    kept = {(p['detection_name'], p['detection_score']) for p in res['results']['a']}
    assert kept == {('meteor', 0.9), ('meteor', 0.4), ('platform', 0.8), ('rover', 0.7)}
