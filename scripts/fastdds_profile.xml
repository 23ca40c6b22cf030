<?xml version="1.0" encoding="UTF-8" ?>
<!-- FastDDS profile for GSDrive-ROS (loaded through FASTRTPS_DEFAULT_PROFILES_FILE by
     scripts/env.sh). The default shared-memory segment (512 KB per participant) overflows
     with six 448x256 rgb8 images per tick; 16 MB delivers them all. UDPv4 stays on
     127.0.0.1 so nothing leaves the machine. -->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>gsdrive_shm</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>gsdrive_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="gsdrive_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>gsdrive_shm</transport_id>
          <transport_id>gsdrive_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
