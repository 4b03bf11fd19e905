"""ROS 2 layer of SCAFusion: thin rclpy node, bag player and offline replay.

On a rover the node shares its cores with the planner and localisation. OpenMP's default
wait policy spins idle torch threads for a while after every parallel region, which a busy
neighbour process turns into lost time slices for both; the node, replay and demo therefore
run with passive OpenMP waits (``OMP_WAIT_POLICY=PASSIVE``) unless the environment already
sets a policy. This must happen before torch is first imported, hence here.
"""
import os

os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
