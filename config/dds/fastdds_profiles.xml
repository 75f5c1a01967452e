<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant defaults for the stereo_mocap graph (Jazzy ships Fast DDS 2.x, which
  reads this file from FASTRTPS_DEFAULT_PROFILES_FILE; stereo_mocap's graph, demo and tests
  set it unless the user already did).

  Discovery and the writers' heartbeat only: transports and the discovery range are left to
  rmw_fastrtps (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST keeps the traffic on this host).

  Why: measured here, a participant that joins a running graph of five processes is often
  matched with one of them only at that peer's next periodic announcement (Fast DDS default:
  every 3 s), so a restarted node took up to 3.7 s to be connected to all five. Announcing
  every 0.5 s bounds that at about 0.8 s (eight trials), for a few hundred bytes per
  participant per announcement on loopback.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="stereo_mocap_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>500000000</nanosec>
          </leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <!--
    Writers announce what they hold every 0.1 s instead of every 3 s (Fast DDS default): a
    reliable reader asks for a lost message again only when it hears of it, and the last
    messages of a stream have no later message to carry that news. Measured in make demo's
    loop on a loaded machine: with 3 s, a run's last 34 ground-truth messages never reached
    the recorder before it stopped.
  -->
  <data_writer profile_name="stereo_mocap_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
