<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for high-rate event streams on one host: a 64 MiB shared-memory segment (the default 512 KiB
     overflows with two 5 Mev/s cameras and best-effort readers then lose packets). Use it with
     FASTRTPS_DEFAULT_PROFILES_FILE=config/fastdds_shm.xml (the node benchmark does). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_big</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
      <port_queue_capacity>4096</port_queue_capacity>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="big_shm" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_big</transport_id>
      </userTransports>
      <useBuiltinTransports>true</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
