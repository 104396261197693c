<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for a rig on one machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).
     Discovery announcements go to 127.0.0.1 only (rmw_fastrtps adds that peer); this profile
     (1) widens the range of participant ports probed on it from Fast DDS's default 4 to 32,
         so that a rig of 6+ processes (5 nodes, the launcher, tools) discovers every pair, and
     (2) binds UDP to the loopback interface only, so no DDS datagram ever leaves the machine,
     (3) has reliable writers send a heartbeat every 50 ms (Fast DDS's default: 3 s), so that their
         readers acknowledge within 50 ms: a writer's wait for every reader's acknowledgement (a node's
         shut-down, the PDTC's list of step messages kept for a restart) takes that long, not up to 3 s,
         and a sample lost in a reader's full queue is repaired that soon (as in pdtm_ros/launch/multihost.py),
     (4) has reliable writers ignore a reader's negative acknowledgement of a sample sent less than 10 ms ago
         (nackSupressionDuration; Fast DDS's default: 0).  Every sample sent to a remote reliable reader
         restarts that reader's suppression timer; with a duration of 0 the timer has always fired by the
         next sample, so each restart wakes the participant's event thread: one thread wake-up per sample
         per reader, 15 % of the composed plant's and of the AC's time in sim clock (py-spy, cond_signal).
         With 10 ms a restart finds the timer still running and wakes nothing (bench/bench_dds.py: 2.1-2.8
         event-thread wake-ups per round trip -> 0.06-0.11); a repair request comes at most 10 ms later,
     (5) has each participant announce itself every 250 ms (leaseAnnouncement; Fast DDS's default: 3 s).  A
         participant that joins a running rig (a node, `pdtm status | estop`, the console) learns of the
         others only from their periodic announcements: with 3 s it waited 0-3 s for each (measured 0.0-2.8 s,
         bench/bench_dds.py), which was most of an e-stop's 3 s and of a rig's start; with 250 ms, 0-0.25 s.
         The cost: 4 small datagrams a second per participant and probed port.
     Shared memory carries the data between processes as usual. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>pdtm_udp_loopback</transport_id>
        <type>UDPv4</type>
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>pdtm_shm</transport_id>
        <type>SHM</type>
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="pdtm_localhost" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>pdtm_shm</transport_id>
          <transport_id>pdtm_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <discovery_config>
            <leaseAnnouncement>
              <sec>0</sec>
              <nanosec>250000000</nanosec>
            </leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
    <data_writer profile_name="pdtm_localhost_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>50000000</nanosec>
        </heartbeatPeriod>
        <nackSupressionDuration>
          <sec>0</sec>
          <nanosec>10000000</nanosec>
        </nackSupressionDuration>
      </times>
    </data_writer>
  </profiles>
</dds>
