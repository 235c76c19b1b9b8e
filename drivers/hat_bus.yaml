# sewtwin bus file: every axis of the built-in hat cell on one CAN bus.
# Format: docs/drivers.md, "The bus file" (every key, unit and default). Modelled on the
# conventions of ros2_canopen's bus.yml: `master` is the host, `defaults` are inherited by
# every node, `nodes` names each axis. Both protocols are described: `sewtwin stream
# --protocol cia402` uses node_id, `--protocol dbc` uses dbc_slot.
format: sewtwin-bus
version: 1

master:
  protocol: dbc             # dbc | cia402 (the command line's --protocol overrides)
  node_id: 127              # cia402: the host's own node id; drives consume its heartbeat
  heartbeat_ms: 50          # host heartbeat period (cia402 0x77F, dbc HOST_CONTROL)

defaults:
  eds: builtin:cia402_drive.eds
  counts_per_rad: 1.0e+7    # position increments per rad (0x607A, 0x6064)
  sign: 1
  zero_offset_rad: 0.0
  heartbeat_ms: 50          # drive heartbeat (0x1017); its loss stops the stream
  host_loss:                # the drive's own reaction when the host falls silent
    reaction: quick_stop    # 0x6007 abort connection option code 3
    timeout_ms: 150         # heartbeat consumer time for the host (0x1016 sub 1)

nodes:
  joint_1: {role: arm, index: 1, node_id: 1, dbc_slot: 1}
  joint_2: {role: arm, index: 2, node_id: 2, dbc_slot: 2}
  joint_3: {role: arm, index: 3, node_id: 3, dbc_slot: 3}
  joint_4: {role: arm, index: 4, node_id: 4, dbc_slot: 4}
  joint_5: {role: arm, index: 5, node_id: 5, dbc_slot: 5}
  joint_6: {role: arm, index: 6, node_id: 6, dbc_slot: 6}
  positioner_1:             # turns the template about its vertical axis (brim)
    role: positioner
    index: 1
    node_id: 7
    dbc_slot: 7
    limits: {max_acceleration_rad_s2: 10.0}
  positioner_2:             # tilts the template
    role: positioner
    index: 2
    node_id: 8
    dbc_slot: 8
    limits: {max_acceleration_rad_s2: 10.0}
  needle:                   # sewing head main shaft: one turn per stitch
    role: needle
    node_id: 9
    dbc_slot: 9             # the 48-bit slot: the shaft turns ~250 times per hat
    encoder_counts_per_rev: 16384
    gear_ratio: 1.0
    penetration_rad: 2.0    # needle point enters the fabric 2.0 rad after top dead centre
    limits: {max_acceleration_rad_s2: 20000.0}
