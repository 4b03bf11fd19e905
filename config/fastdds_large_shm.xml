<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS (2.14, ROS 2 Jazzy rmw_fastrtps_cpp) transport profile for big PointCloud2 topics.

  Fast DDS defaults give every participant a 512 KB shared-memory segment: a 740 KB 32-beam
  cloud does not fit, falls back to UDP, is fragmented into ~12 datagrams and, best-effort,
  is lost whenever one fragment is. This profile gives shared memory a 256 MB segment and
  keeps UDPv4 for other hosts. A writer's segment holds each sample until every reader has
  taken it: 256 MB is about 70 clouds of 128 beams (3.7 MB), so a stalled reader loses
  nothing for seconds (64 MB lost clouds under load, docs/transport.md).

  Every process of the graph that publishes or subscribes big clouds must load it (the
  segment is the receiver's, the choice of transport the sender's):
    export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>
  scafusion node does it itself when the parameter transport.profile is "shm" (this file) or
  a path. See docs/transport.md.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>scafusion_shm</transport_id>
        <type>SHM</type>
        <segment_size>268435456</segment_size>
        <port_queue_capacity>512</port_queue_capacity>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>scafusion_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="scafusion_large_shm" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports>
          <transport_id>scafusion_shm</transport_id>
          <transport_id>scafusion_udp</transport_id>
        </userTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
