<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS: a shared-memory segment large enough for camera images (docs/ros.md, "QoS").
     Fast DDS's default segment is 512 kB: a 640x480 rgb8 image (921,600 bytes) does not fit, goes over UDP in
     fragments, and over best effort (sensor-data QoS) a lost fragment loses the image. Use with
     FASTDDS_DEFAULT_PROFILES_FILE=.../large_images.xml in the camera driver's and the follower's environment. -->
<profiles xmlns="http://www.eprosima.com">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>visform_shm_16mb</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>visform_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="visform_large_images" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>visform_shm_16mb</transport_id>
        <transport_id>visform_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
