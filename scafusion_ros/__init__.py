"""ROS 2 layer of SCAFusion: thin rclpy node, bag player and offline replay.

On a rover the node shares its cores with the planner and localisation. torch's OpenMP
runtime (libgomp) spins idle threads for about 300,000 iterations after every parallel region
by default; beside a busy neighbour process those spins take the time slices the other torch
thread needs, and the lunar-lite forward slowed 3.4-3.9x (``bench/model.py`` contended_*).
A passive policy (``OMP_WAIT_POLICY=PASSIVE``, threads sleep at once) fixes that but makes
the quiet forward 2.2-2.3x slower (a futex wake-up around each of the frame's many small
parallel ops). The node, replay and demo therefore spin briefly and then sleep:
``GOMP_SPINCOUNT=3000`` (quiet forward unchanged, 2.1x when contended), unless the
environment already sets ``GOMP_SPINCOUNT`` or ``OMP_WAIT_POLICY``. This must happen before
torch is first imported, hence here.
"""
import os

if 'OMP_WAIT_POLICY' not in os.environ and 'GOMP_SPINCOUNT' not in os.environ:
    os.environ['GOMP_SPINCOUNT'] = '3000'
