# sewtwin cell: the hat's seams on a second cell of different kinematics. A UFactory xArm6
# (pybullet_data, 6 axes, 0.7 m reach) carries the sewing head; the template stands on a
# tilt-rotate positioner (the welding kind): joint 1 tilts the table about a horizontal axis
# (world -y), joint 2 turns the table about its own normal, 0.12 m above the tilt axis.
# The hand-written schedule is the paper's, translated: the crown sewn with the cap's front
# tilted up ([pi/2, 0]), a blended transition to the table level, the brim sewn while the
# table turns at 50/360*pi rad/s. `sewtwin simulate --positioner auto` lets sewtwin choose
# instead (docs/positioner.md). Units in the keys; poses {position_m, quaternion_xyzw}.
name: tilt-rotate
arm:
  urdf: pybullet_data:xarm/xarm6_robot.urdf
  base:                               # on a 0.25 m pedestal
    position_m: [0.0, 0.0, 0.25]
    quaternion_xyzw: [0.0, 0.0, 0.0, 1.0]
  flange_link: link6                  # the xArm6's last link
  tool:
    position_m: [0.0, 0.0, 0.2]
    quaternion_xyzw: [0.0, 0.0, 0.0, 1.0]
  home_rad: [0.5191, -0.2277, -1.382, 0.0, 1.6097, 0.5191]   # IK start of the hand schedule
positioner:                           # tilt-rotate, standard DH: tilt about temp z, then turn
  dh:
    - {alpha_rad: -pi/2, a_m: 0.0, d_m: 0.0, theta_offset_rad: 0.0}
    - {alpha_rad: 0.0, a_m: 0.0, d_m: 0.12, theta_offset_rad: 0.0}
  lower_rad: [-2.0, -6.5]
  upper_rad: [2.0, 6.5]
  max_velocity_rad_per_s: [0.8, 1.5]
  max_acceleration_rad_per_s2: [1.5, 3.0]
T_world_temp:                         # tilt axis 0.35 m up, temp z along world -y (Rx(90 deg))
  position_m: [0.5, -0.2, 0.35]
  quaternion_xyzw: [0.7071068, 0.0, 0.0, 0.7071068]
template:
  kind: ellipsoid_crown
  semi_axes_m: [0.1, 0.084]
  height_m: 0.12
  brim_z_m: 0.03
  band_height_m: 0.025
process:
  sampling_time_s: 0.1
  stitch_length_m: 0.003
  needle_rate_per_min: 1000
  nurbs_degree: 5
  fit: interpolate
  parametrization: centripetal
  feed_method: exact
  orientation: spline
  transition_speed_m_per_s: 0.05
segments:
  - name: crown                       # front of the cap over the top; key points 1-4
    kind: sew
    positioner: {hold_rad: [pi/2, 0]}
    points_m:                         # seam points in pbase
      - [0.1000000, 0.0000000, 0.0300000]
      - [0.0987688, 0.0000000, 0.0487721]
      - [0.0945519, 0.0000000, 0.0690682]
      - [0.0866025, 0.0000000, 0.0900000]
      - [0.0754710, 0.0000000, 0.1087271]
      - [0.0615661, 0.0000000, 0.1245613]
      - [0.0453990, 0.0000000, 0.1369208]
      - [0.0258819, 0.0000000, 0.1459111]
      - [0.0034899, 0.0000000, 0.1499269]
      - [-0.0173648, 0.0000000, 0.1481769]
    key_poses:                        # normal: outward fabric normal in pbase
      - {point: 0, label: '1', normal: [1.000000, 0.000000, 0.000000]}
      - {point: 3, label: '2', normal: [0.901127, 0.000000, 0.433555]}
      - {point: 6, label: '3', normal: [0.521648, 0.000000, 0.853161]}
      - {point: 9, label: '4', normal: [-0.207009, 0.000000, 0.978339]}
  - name: crown-to-brim               # needle lifted; key point 4 -> 5
    kind: transition
    # The paper interpolates the joints linearly ({linear_rad: {from, to}} does that);
    # a linear profile steps the positioner's speed at both ends, and with it the arm's
    # joint speeds. blend_rad goes from -> to with the neighbouring segments' joint
    # speeds at its ends (quintic, zero acceleration there), so nothing steps.
    positioner: {blend_rad: {from: [pi/2, 0], to: [0, 0]}}
    duration_s: 4.0                   # (none: length / transition speed, 5.1 s;
                                      #  the wrist's joint 5 then runs out of range)
    lift_m: 0.015
    via_m:                            # clearance waypoints over the crown, in pbase
      - [-0.0608826, -0.0037333, 0.1624421]
      - [-0.0993985, -0.0217326, 0.1223492]
      - [-0.1141603, -0.0445718, 0.0713456]
  - name: brim                        # the head-size seam; key points 5-10
    kind: sew
    # joint 1 turns counter-clockwise at 50/360*pi rad/s while the needle sews
    # clockwise around the oval, so the arm itself moves slowly (paper Fig. 10)
    positioner: {velocity: {start_rad: [0, 0], rate_rad_per_s: [0, 50/360*pi]}}
    points_m:
      - [-0.0848048, -0.0445132, 0.0300000]
      - [-0.0992546, -0.0102370, 0.0300000]
      - [-0.0945519, 0.0273477, 0.0300000]
      - [-0.0719340, 0.0583513, 0.0300000]
      - [-0.0342020, 0.0789342, 0.0300000]
      - [0.0087156, 0.0836804, 0.0300000]
      - [0.0500000, 0.0727461, 0.0300000]
      - [0.0829038, 0.0469722, 0.0300000]
      - [0.0987688, 0.0131405, 0.0300000]
      - [0.0956305, -0.0245592, 0.0300000]
      - [0.0743145, -0.0562070, 0.0300000]
      - [0.0390731, -0.0773224, 0.0300000]
      - [-0.0052336, -0.0838849, 0.0300000]
      - [-0.0469472, -0.0741676, 0.0300000]
    key_poses:
      - {point: 0, label: '5', normal: [-0.802346, -0.596859, 0.000000]}
      - {point: 3, label: '6', normal: [-0.656299, 0.754501, 0.000000]}
      - {point: 6, label: '7', normal: [0.436365, 0.899770, 0.000000]}
      - {point: 9, label: '8', normal: [0.939694, -0.342016, 0.000000]}
      - {point: 11, label: '9', normal: [0.335848, -0.941916, 0.000000]}
      - {point: 13, label: '10', normal: [-0.407809, -0.913067, 0.000000]}
