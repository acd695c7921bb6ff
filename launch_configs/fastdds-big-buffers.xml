<?xml version="1.0" encoding="UTF-8"?>
<!-- For rclpy (Fast DDS) nodes that take the camera's images: 640x480 rgb8 frames are 900 KB,
     and with Linux's default 208 KB socket buffer Fast DDS drops fragments of nearly every one.
     Point FASTRTPS_DEFAULT_PROFILES_FILE (and FASTDDS_DEFAULT_PROFILES_FILE) here; the 4 MB it
     asks for needs net.core.rmem_max at least that large. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="big_buffers" is_default_profile="true">
    <rtps><listenSocketBufferSize>4194304</listenSocketBufferSize></rtps>
  </participant>
</profiles>
