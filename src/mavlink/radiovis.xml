<?xml version="1.0"?>
<!--
  radiovis MAVLink dialect: three messages added to the standard set (ardupilotmega + common).
  Standalone on purpose (no <include>): build.rs generates the Rust bindings with
  mavlink-bindgen and src/mavlink/dialect.rs dispatches by id between
  mavlink::dialects::ardupilotmega::MavMessage and these messages; the Python side generates
  combined modules with mavgen at test time (tests/pymavlink/gen_dialect.py). docs/mavlink.md
  describes every field.
  Ids 61500..61502 are free in the mavlink crate's compiled ardupilotmega dialect
  (src/mavlink/dialect.rs test radiovis_ids_free_in_ardupilotmega), in the crate's
  ardupilotmega/common/all XML and in pymavlink's `all` dialect
  (tests/pymavlink/test_dialect.py; mavgen also refuses duplicate ids when it merges this file
  with ardupilotmega.xml and all.xml).
-->
<mavlink>
  <version>3</version>
  <messages>
    <message id="61500" name="RADIOVIS_RSSI">
      <description>Received signal strength of the radio beacon, one per measurement. Sent by the radio receiver component.</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp of the measurement (UNIX epoch or time since boot; the receiver's clock, microseconds).</field>
      <field type="float" name="rssi_dbm" units="dBm">Received signal strength, dBm.</field>
      <field type="float" name="noise_dbm" units="dBm" invalid="NaN">Noise floor, dBm. NaN if unknown.</field>
      <field type="uint32_t" name="beacon_id">Identifier of the beacon the measurement belongs to (no unit).</field>
      <field type="uint8_t" name="receiver_id">Receiver / antenna instance on the vehicle (no unit, 0 = first).</field>
    </message>
    <message id="61501" name="RADIOVIS_DETECTION">
      <description>Camera detector result, one per processed frame whether or not the target was seen (a frame without the target is information). Sent by the camera component.</description>
      <field type="uint64_t" name="time_usec" units="us">Exposure timestamp of the frame, microseconds.</field>
      <field type="uint32_t" name="frame_seq">Frame sequence number (no unit), increments by one per camera frame.</field>
      <field type="uint8_t" name="detected">1 if the target was detected in this frame, 0 otherwise (no unit).</field>
      <field type="float" name="u" invalid="NaN">Horizontal image coordinate of the detection, normalised 0..1 (0 = left edge, 1 = right edge; no unit). NaN when not detected.</field>
      <field type="float" name="v" invalid="NaN">Vertical image coordinate of the detection, normalised 0..1 (0 = top edge, 1 = bottom edge; no unit). NaN when not detected.</field>
      <field type="float" name="confidence">Detector confidence, 0..1 (no unit). 0 when not detected.</field>
      <field type="uint16_t" name="class_id">Detector class id of the target (no unit).</field>
    </message>
    <message id="61502" name="RADIOVIS_ESTIMATE">
      <description>The radiovis service's belief about the target position (local NED frame of the vehicle's EKF origin). For the GCS and for tests.</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp of the estimate, microseconds.</field>
      <field type="float" name="mean_n_m" units="m">Posterior mean, north, metres.</field>
      <field type="float" name="mean_e_m" units="m">Posterior mean, east, metres.</field>
      <field type="float" name="map_n_m" units="m">Maximum a posteriori (MAP) position, north, metres.</field>
      <field type="float" name="map_e_m" units="m">Maximum a posteriori (MAP) position, east, metres.</field>
      <field type="float" name="cov_nn" units="m^2">Posterior covariance, north-north, square metres.</field>
      <field type="float" name="cov_ne" units="m^2">Posterior covariance, north-east, square metres.</field>
      <field type="float" name="cov_ee" units="m^2">Posterior covariance, east-east, square metres.</field>
      <field type="float" name="n_eff">Effective sample size of the particle set (no unit).</field>
      <field type="float" name="energy_used_m" units="m">Energy used so far, expressed as path length flown, metres.</field>
      <field type="uint32_t" name="particles">Number of particles in the filter (no unit).</field>
      <field type="uint32_t" name="first_detection_seq">frame_seq of the first RADIOVIS_DETECTION with detected=1; UINT32_MAX if none yet (no unit).</field>
      <field type="uint8_t" name="detected">1 once the target has been detected by the camera, 0 otherwise (no unit).</field>
    </message>
  </messages>
</mavlink>
