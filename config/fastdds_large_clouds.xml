<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for dpcr_ros with large point clouds (docs/ROS_INTERFACE.md, "Large clouds").

  With Fast DDS's built-in transports, best-effort samples larger than about 512 KiB are lost between processes on
  one machine (measured: 468 KiB arrive, 585 KiB and larger do not), and real clouds are bigger (a 3DMatch fragment
  ~3 MB, a 64-beam scan ~2 MB): the node would see silence. This profile gives every participant a 64 MiB
  shared-memory segment, so a whole cloud fits, plus UDPv4 for other machines. Use it on BOTH sides (the driver
  publishing the clouds and verifier_node):

    export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix dpcr_ros)/share/dpcr_ros/config/fastdds_large_clouds.xml
    export RMW_FASTRTPS_USE_QOS_FROM_XML=0   # QoS stays as the node declares it (sensor data for clouds)
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>dpcr_shm_large</transport_id>
      <type>SHM</type>
      <!-- bytes; a sample must fit in the writer's segment, with room for the history of a few -->
      <segment_size>67108864</segment_size>
      <maxMessageSize>16777216</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>dpcr_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="dpcr_large_clouds" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>dpcr_shm_large</transport_id>
        <transport_id>dpcr_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
