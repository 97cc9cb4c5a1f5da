<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile that rosenv.ros_env points FASTRTPS_DEFAULT_PROFILES_FILE at (unless one is set).

  Why: under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, rmw_fastrtps 8.4 replaces the transports with
  its own UDPv4 and shared-memory pair, so no profile can remove shared memory there. Fast DDS
  2.14.5's shared-memory transport livelocked graph start-ups here (docs/experiments.md, issue #23).
  A participant only receives user data on the locators it announces, so announcing one UDPv4
  locator on 127.0.0.1 keeps every topic off shared memory: discovery is unicast on 127.0.0.1 as
  before, and user data now is too. Nothing leaves loopback.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="physreflect_loopback_udp" is_default_profile="true">
      <rtps>
        <defaultUnicastLocatorList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </defaultUnicastLocatorList>
      </rtps>
    </participant>
  </profiles>
</dds>
