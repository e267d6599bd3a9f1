<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for large messages (LiDAR clouds, camera images) between processes on one host.

  A 35k-point nuScenes sweep is ~700 kB. Fast DDS's default shared-memory segment is 512 kB, so such a
  sample does not fit and falls back to UDP, where it is cut into ~64 kB fragments; with best-effort
  (sensor-data) QoS one lost fragment loses the whole cloud. A large SHM segment carries the whole
  sample in shared memory, so nothing is fragmented and no data packet goes to any network interface.
  UDP stays for discovery, bound to loopback only.

  Use:  export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
        export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>   (Fast DDS 2.x, ROS 2 Jazzy)
        export FASTDDS_DEFAULT_PROFILES_FILE=<this file>    (Fast DDS 3.x, ROS 2 Kilted and later)
  The sender's segment is what matters; give the same profile to every process for symmetry.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large_data</transport_id>
      <type>SHM</type>
      <!-- 64 MiB: several full clouds and images in flight per participant. -->
      <segment_size>67108864</segment_size>
      <port_queue_capacity>512</port_queue_capacity>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="lidar_grounding_large_data" is_default_profile="true">
    <rtps>
      <useBuiltinTransports>false</useBuiltinTransports>
      <userTransports>
        <transport_id>shm_large_data</transport_id>
        <transport_id>udp_loopback</transport_id>
      </userTransports>
    </rtps>
  </participant>
</profiles>
