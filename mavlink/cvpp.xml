<?xml version="1.0"?>
<!--
  cvpp-sitl MAVLink dialect: common.xml, a few of ArduPilot's own messages, and one status
  message of the CVPP quadcopter.

  The vehicle identifies as ArduCopter, and ground stations read some ArduPilot-only messages
  from it (SIMSTATE, WIND, EKF_STATUS_REPORT with its EKF_STATUS_FLAGS). Those are defined below
  exactly as in ardupilotmega.xml (same ids, fields and so CRC_EXTRA; tests/test_dialect.py
  checks each against pymavlink's ardupilotmega), instead of including ardupilotmega.xml whole,
  which would make the generated module more than 2 MiB for the three messages we send.

  Message id range: CVPP_STATUS uses 52900. MAVLink's all.xml lists 52100..59999 as the next range
  still to be allocated (csAirLink holds 52000..52099, Herelink/cubepilot 50000..50099, storm32
  60000..60049); 52900 sits well inside that free range, so it clashes with no dialect in
  pymavlink's all.xml. Clients that do not know the message (MAVProxy with ardupilotmega,
  QGroundControl, MAVSDK) see an unknown message id and skip it.

  Regenerate the Python module with `python scripts/gen_dialect.py` after any change here.
-->
<mavlink>
  <include>common.xml</include>
  <dialect>152</dialect>
  <enums>
    <enum name="EKF_STATUS_FLAGS" bitmask="true">
      <description>Flags in EKF_STATUS message.</description>
      <entry value="1" name="EKF_ATTITUDE">
        <description>Set if EKF's attitude estimate is good.</description>
      </entry>
      <entry value="2" name="EKF_VELOCITY_HORIZ">
        <description>Set if EKF's horizontal velocity estimate is good.</description>
      </entry>
      <entry value="4" name="EKF_VELOCITY_VERT">
        <description>Set if EKF's vertical velocity estimate is good.</description>
      </entry>
      <entry value="8" name="EKF_POS_HORIZ_REL">
        <description>Set if EKF's horizontal position (relative) estimate is good.</description>
      </entry>
      <entry value="16" name="EKF_POS_HORIZ_ABS">
        <description>Set if EKF's horizontal position (absolute) estimate is good.</description>
      </entry>
      <entry value="32" name="EKF_POS_VERT_ABS">
        <description>Set if EKF's vertical position (absolute) estimate is good.</description>
      </entry>
      <entry value="64" name="EKF_POS_VERT_AGL">
        <description>Set if EKF's vertical position (above ground) estimate is good.</description>
      </entry>
      <entry value="128" name="EKF_CONST_POS_MODE">
        <description>EKF is in constant position mode and does not know it's absolute or relative position.</description>
      </entry>
      <entry value="256" name="EKF_PRED_POS_HORIZ_REL">
        <description>Set if EKF's predicted horizontal position (relative) estimate is good.</description>
      </entry>
      <entry value="512" name="EKF_PRED_POS_HORIZ_ABS">
        <description>Set if EKF's predicted horizontal position (absolute) estimate is good.</description>
      </entry>
      <entry value="32768" name="EKF_GPS_GLITCHING">
        <description>Set if EKF believes the GPS input data is faulty.</description>
      </entry>
      <entry value="1024" name="EKF_UNINITIALIZED">
        <description>Set if EKF has never been healthy.</description>
      </entry>
    </enum>
    <enum name="CVPP_STATUS_FLAGS" bitmask="true">
      <description>State bits of the CVPP vehicle's fault handling (CVPP_STATUS.flags).</description>
      <entry value="1" name="CVPP_STATUS_FLAGS_FAULT_PRESENT">
        <description>A propeller's pitch servo is stuck (stuck_prop is 1..4).</description>
      </entry>
      <entry value="2" name="CVPP_STATUS_FLAGS_FAULT_LAW_ACTIVE">
        <description>The onboard controller runs the stuck-fault law (yaw left free to spin).</description>
      </entry>
      <entry value="4" name="CVPP_STATUS_FLAGS_ZERO_SPIN_ACHIEVABLE">
        <description>The stuck angle admits an omega0 within limits at which the self-spin rate r* is zero (eq. (20)).</description>
      </entry>
      <entry value="8" name="CVPP_STATUS_FLAGS_OMEGA0_AUTO">
        <description>omega0 is chosen automatically (retuned toward the zero-spin value after a fault).</description>
      </entry>
      <entry value="16" name="CVPP_STATUS_FLAGS_PITCH_SATURATED">
        <description>At least one commanded propeller pitch is at its limit.</description>
      </entry>
    </enum>
    <enum name="CVPP_FDI_STATE">
      <description>What the onboard fault detector believes (CVPP_STATUS.fdi_state).</description>
      <entry value="0" name="CVPP_FDI_STATE_HEALTHY">
        <description>Every pitch servo follows its command.</description>
      </entry>
      <entry value="1" name="CVPP_FDI_STATE_SUSPECTED">
        <description>The residuals say something is wrong; no propeller is isolated yet.</description>
      </entry>
      <entry value="2" name="CVPP_FDI_STATE_ISOLATED">
        <description>Propeller fdi_prop's pitch is stuck at about fdi_angle_rad; the stuck-propeller law is in force.</description>
      </entry>
      <entry value="3" name="CVPP_FDI_STATE_OFF">
        <description>No detector runs: the fault is known to the controller when injected (fault knowledge "oracle", the paper's assumption).</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="164" name="SIMSTATE">
      <description>Status of simulation environment, if used.</description>
      <field type="float" name="roll" units="rad">Roll angle.</field>
      <field type="float" name="pitch" units="rad">Pitch angle.</field>
      <field type="float" name="yaw" units="rad">Yaw angle.</field>
      <field type="float" name="xacc" units="m/s/s">X acceleration.</field>
      <field type="float" name="yacc" units="m/s/s">Y acceleration.</field>
      <field type="float" name="zacc" units="m/s/s">Z acceleration.</field>
      <field type="float" name="xgyro" units="rad/s">Angular speed around X axis.</field>
      <field type="float" name="ygyro" units="rad/s">Angular speed around Y axis.</field>
      <field type="float" name="zgyro" units="rad/s">Angular speed around Z axis.</field>
      <field type="int32_t" name="lat" units="degE7">Latitude.</field>
      <field type="int32_t" name="lng" units="degE7">Longitude.</field>
    </message>
    <message id="168" name="WIND">
      <description>Wind estimation.</description>
      <field type="float" name="direction" units="deg">Wind direction (that wind is coming from).</field>
      <field type="float" name="speed" units="m/s">Wind speed in ground plane.</field>
      <field type="float" name="speed_z" units="m/s">Vertical wind speed.</field>
    </message>
    <message id="193" name="EKF_STATUS_REPORT">
      <description>EKF Status message including flags and variances.</description>
      <field type="uint16_t" name="flags" enum="EKF_STATUS_FLAGS">Flags.</field>
      <!-- supported flags see EKF_STATUS_FLAGS enum -->
      <field type="float" name="velocity_variance">Velocity variance.</field>
      <!-- below 0.5 is good, 0.5~0.79 is warning, 0.8 or higher is bad -->
      <field type="float" name="pos_horiz_variance">Horizontal Position variance.</field>
      <field type="float" name="pos_vert_variance">Vertical Position variance.</field>
      <field type="float" name="compass_variance">Compass variance.</field>
      <field type="float" name="terrain_alt_variance">Terrain Altitude variance.</field>
      <extensions/>
      <field type="float" name="airspeed_variance">Airspeed variance.</field>
    </message>
    <!-- issue 13: COMPONENT_METADATA, as in MAVLink's common.xml (newer than pymavlink's copy):
         QGroundControl and MAVSDK ask for it at connect to find the parameter metadata. -->
    <message id="397" name="COMPONENT_METADATA">
      <description>Component metadata message, which may be requested using MAV_CMD_REQUEST_MESSAGE. This contains the MAVLink FTP URI and CRC for the component's general metadata file.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="uint32_t" name="file_crc">CRC32 of the general metadata file.</field>
      <field type="char[100]" name="uri">MAVLink FTP URI for the general metadata file (COMP_METADATA_TYPE_GENERAL), which may be compressed with xz. The file contains general component metadata, and may contain URI links for additional metadata (see COMP_METADATA_TYPE). The information is static from boot, and may be generated at compile time. The string needs to be zero terminated.</field>
    </message>
    <message id="52900" name="CVPP_STATUS">
      <description>Fault and spin state of a centrally-powered variable-pitch-propeller quadcopter. Angles and rates in the paper's frame (z up): a positive yaw rate is counter-clockwise seen from above, the opposite sign of MAVLink's NED yawspeed.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot, simulated time).</field>
      <field type="float" name="stuck_angle_rad" units="rad">Pitch angle c of the stuck propeller the controller's law assumes (the onboard belief); 0 when none.</field>
      <field type="float" name="omega0_rad_s" units="rad/s">Common spin rate omega0 of the four propellers (central motor), measured.</field>
      <field type="float" name="omega0_target_rad_s" units="rad/s">Spin rate omega0 the controller is steering toward.</field>
      <field type="float" name="r_star_rad_s" units="rad/s">Predicted equilibrium self-spin yaw rate r* (eq. (14)), paper frame (z up); 0 when healthy.</field>
      <field type="float" name="r_rad_s" units="rad/s">Measured body yaw rate r, paper frame (z up).</field>
      <field type="float" name="c_dagger_rad" units="rad">Threshold c-dagger of the stuck angle above which a zero-spin omega0 exists (eq. (22)).</field>
      <field type="uint16_t" name="flags" enum="CVPP_STATUS_FLAGS" display="bitmask">State bits.</field>
      <field type="uint8_t" name="stuck_prop">Stuck propeller 1..4 the controller's law assumes (the onboard belief); 0 = none.</field>
      <extensions/>
      <field type="uint8_t" name="fdi_state" enum="CVPP_FDI_STATE">State of the onboard fault detector.</field>
      <field type="uint8_t" name="fdi_prop">Propeller the detector isolated, 1..4; 0 = none.</field>
      <field type="float" name="fdi_angle_rad" units="rad">The detector's estimate of the stuck pitch angle c; NaN until isolated.</field>
      <field type="uint32_t" name="fdi_detect_time_boot_ms" units="ms">Time of the detection of the current fault (simulated time since boot); 0 = none.</field>
    </message>
  </messages>
</mavlink>
