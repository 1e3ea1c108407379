<?xml version="1.0"?>
<!--
  swarm.xml: the swarm-deploy MAVLink 2 dialect.

  Standard common.xml messages carry everything they can (HEARTBEAT, DISTANCE_SENSOR,
  LOCAL_POSITION_NED, ATTITUDE, SET_POSITION_TARGET_LOCAL_NED); this file adds only what
  no standard message carries: the end-of-tick marker of a sensor frame and the
  neighbour broadcast.  Message ids 44100..44199 are reserved for this dialect (no
  dialect shipped with pymavlink uses them).  See docs/protocol_mavlink.md.

  common.xml is resolved next to this file at generation time:
  scripts/gen_mavlink_dialect.py copies pymavlink's own message definitions beside it.
-->
<mavlink>
  <include>common.xml</include>
  <version>1</version>
  <enums>
    <enum name="SWARM_FRAME_PART" bitmask="true">
      <description>Parts of one sensor frame, as announced by SWARM_SENSOR_FRAME.parts. Bit i (0..7) is the DISTANCE_SENSOR with id i (sensor ps_i).</description>
      <entry value="1" name="SWARM_FRAME_PART_DISTANCE_0"><description>DISTANCE_SENSOR id 0 (ps0)</description></entry>
      <entry value="2" name="SWARM_FRAME_PART_DISTANCE_1"><description>DISTANCE_SENSOR id 1 (ps1)</description></entry>
      <entry value="4" name="SWARM_FRAME_PART_DISTANCE_2"><description>DISTANCE_SENSOR id 2 (ps2)</description></entry>
      <entry value="8" name="SWARM_FRAME_PART_DISTANCE_3"><description>DISTANCE_SENSOR id 3 (ps3)</description></entry>
      <entry value="16" name="SWARM_FRAME_PART_DISTANCE_4"><description>DISTANCE_SENSOR id 4 (ps4)</description></entry>
      <entry value="32" name="SWARM_FRAME_PART_DISTANCE_5"><description>DISTANCE_SENSOR id 5 (ps5)</description></entry>
      <entry value="64" name="SWARM_FRAME_PART_DISTANCE_6"><description>DISTANCE_SENSOR id 6 (ps6)</description></entry>
      <entry value="128" name="SWARM_FRAME_PART_DISTANCE_7"><description>DISTANCE_SENSOR id 7 (ps7)</description></entry>
      <entry value="256" name="SWARM_FRAME_PART_LOCAL_POSITION_NED"><description>LOCAL_POSITION_NED (pose x, y)</description></entry>
      <entry value="512" name="SWARM_FRAME_PART_ATTITUDE"><description>ATTITUDE (pose yaw)</description></entry>
    </enum>
    <enum name="SWARM_FRAME_FLAGS" bitmask="true">
      <description>Flags of a sensor frame.</description>
      <entry value="1" name="SWARM_FRAME_FLAGS_POSE_VALID"><description>The pose parts hold a valid pose estimate.</description></entry>
    </enum>
    <enum name="SWARM_ROBOT_STATUS">
      <description>Firmware state (runtime.messages.RobotStatus).</description>
      <entry value="0" name="SWARM_ROBOT_STATUS_OK"><description>Running normally.</description></entry>
      <entry value="1" name="SWARM_ROBOT_STATUS_STOPPED_BY_TIMEOUT"><description>Wheels stopped by the firmware: no WheelCommand for 0.5 s.</description></entry>
      <entry value="2" name="SWARM_ROBOT_STATUS_FAULT"><description>A fault stopped the robot.</description></entry>
      <entry value="3" name="SWARM_ROBOT_STATUS_BOOTING"><description>Starting up; readings may not be valid yet.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="44100" name="SWARM_SENSOR_FRAME">
      <description>End-of-tick marker of a sensor frame: sent after the frame's DISTANCE_SENSOR, LOCAL_POSITION_NED and ATTITUDE parts, which share its time_boot_ms. The receiver delivers the frame only when every announced part arrived.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp shared by every part of this frame (time since firmware boot).</field>
      <field type="uint32_t" name="seq">Tick counter of the frame (SensorFrame.seq).</field>
      <field type="uint16_t" name="parts" enum="SWARM_FRAME_PART" display="bitmask">Parts sent before this marker for this frame.</field>
      <field type="uint8_t" name="status" enum="SWARM_ROBOT_STATUS">Firmware state.</field>
      <field type="uint8_t" name="flags" enum="SWARM_FRAME_FLAGS" display="bitmask">Frame flags.</field>
    </message>
    <message id="44101" name="SWARM_NEIGHBOUR_STATE">
      <description>A robot's pose and readings at one tick, broadcast to its neighbours. Pose in the swarm's world frame (x forward, y left, yaw counter-clockwise from +x), not NED.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Time of the tick (NeighbourState.time_s, milliseconds).</field>
      <field type="uint32_t" name="seq">Tick counter (NeighbourState.seq).</field>
      <field type="float" name="x" units="m">World x.</field>
      <field type="float" name="y" units="m">World y.</field>
      <field type="float" name="yaw" units="rad">Heading, counter-clockwise from world +x (not wrapped).</field>
      <field type="uint16_t[8]" name="distances" units="cm">Readings ps0..ps7 as DISTANCE_SENSOR.current_distance: max_distance + 1 (51) = nothing seen.</field>
      <field type="uint8_t" name="robot_id">Robot id of the sender (equals the header's system id).</field>
    </message>
  </messages>
</mavlink>
