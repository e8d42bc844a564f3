<?xml version="1.0"?>
<!--
  cvpp-sitl MAVLink dialect: common.xml plus one status message of the CVPP quadcopter.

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
  </enums>
  <messages>
    <message id="52900" name="CVPP_STATUS">
      <description>Fault and spin state of a centrally-powered variable-pitch-propeller quadcopter. Angles and rates in the paper's frame (z up): a positive yaw rate is counter-clockwise seen from above, the opposite sign of MAVLink's NED yawspeed.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot, simulated time).</field>
      <field type="float" name="stuck_angle_rad" units="rad">Pitch angle c of the stuck propeller; 0 when no propeller is stuck.</field>
      <field type="float" name="omega0_rad_s" units="rad/s">Common spin rate omega0 of the four propellers (central motor), measured.</field>
      <field type="float" name="omega0_target_rad_s" units="rad/s">Spin rate omega0 the controller is steering toward.</field>
      <field type="float" name="r_star_rad_s" units="rad/s">Predicted equilibrium self-spin yaw rate r* (eq. (14)), paper frame (z up); 0 when healthy.</field>
      <field type="float" name="r_rad_s" units="rad/s">Measured body yaw rate r, paper frame (z up).</field>
      <field type="float" name="c_dagger_rad" units="rad">Threshold c-dagger of the stuck angle above which a zero-spin omega0 exists (eq. (22)).</field>
      <field type="uint16_t" name="flags" enum="CVPP_STATUS_FLAGS" display="bitmask">State bits.</field>
      <field type="uint8_t" name="stuck_prop">Stuck propeller 1..4; 0 = none.</field>
    </message>
  </messages>
</mavlink>
