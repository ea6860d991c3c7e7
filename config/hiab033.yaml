# hdlr-gateway: the HIAB033 lab crane with its 3-DOF wrist (docs/methods.md §1) on real hardware.
# It is the crane of default.yaml with the same kinematics, extrinsics, loop and pipeline
# and the same key layout (hdlr/<machine>/<boom>/...); there is no sim: section.
#
# Drivers: encoders canopen_encoders (drivers/canopen_encoders.py), valves modbus_valves
# (drivers/modbus_valves.py; ads_valves for a Beckhoff PLC), marker natnet
# (drivers/natnet.py), slam stereo_vo (drivers/stereo_vo.py: the ZED camera, visual
# odometry and the ArUco markers). Each driver block is checked by its driver's own schema
# (`hdlr-gateway check-config config/hiab033.yaml`).
# The addresses are those of the lab LAN (192.168.1.0/24); change them for another site.
machine: hiab033
boom: boom1

loop:
  rate_hz: 1000               # 1000 or 500
  sched_fifo_priority: 80     # null: do not ask for SCHED_FIFO
  lock_memory: true           # mlockall(MCL_CURRENT | MCL_FUTURE)
  cpu_affinity: null          # e.g. [1] to pin the core process
  telemetry_ring: 4096        # core -> io records (4 s at 1 kHz)

processes:
  restart_children: true
  max_restarts: 5
  heartbeat_timeout_ms: 500
  camera_process: true

zenoh:
  mode: peer
  # Listens on every interface so the cabin UI on the machine LAN can connect.  Anyone on
  # that network reaches the gateway: commands (cmd/**) must be limited by Zenoh access
  # control (docs/architecture.md "Zenoh interface"); use "tcp/127.0.0.1:7447" for a bench setup.
  listen: ["tcp/0.0.0.0:7447"]
  connect: []                 # e.g. ["tcp/<router>:7447"] for a site router
  multicast_scouting: false   # off on the machine network; peers connect explicitly
  rates_hz: {joints: 50, tcp/kinematic: 50, tcp/slam: 50, tcp/marker: 50, health: 2}

kinematics:                  # standard DH: Rz(theta) Tz(d) Tx(a) Rx(alpha); rad, m
  joints:
    - {name: rotation, type: revolute, alpha: 1.5707963267948966, a: 0.2, d: 1.0, lower: -2.8, upper: 2.8}
    - {name: lift,     type: revolute, alpha: 0.0,                a: 2.5,         lower: -0.35, upper: 1.3}
    - {name: tilt,     type: revolute, alpha: 1.5707963267948966, a: 0.3, offset: 1.5707963267948966, lower: -2.4, upper: 0.6}
    - {name: wrist1,   type: revolute, alpha: 1.5707963267948966, d: 2.0, lower: -3.14159, upper: 3.14159}
    - {name: wrist2,   type: revolute, alpha: -1.5707963267948966,         lower: -2.0, upper: 2.0}
    - {name: wrist3,   type: revolute, alpha: 0.0,                d: 0.15, lower: -3.14159, upper: 3.14159}

encoders:                     # absolute encoders, CANopen CiA 406, one node per joint
  timeout_ms: 50
  driver:
    type: canopen_encoders
    bus: {interface: socketcan, channel: can0, bitrate: 500000}   # the link is brought up by the host (ip link / networkd)
    tpdo: {mode: sync, sync_every: 1}
    sync: {producer: true, period_ms: 4.0}    # 250 Hz position PDOs
    heartbeat_ms: 100
    heartbeat_timeout_ms: 300
    pdo_timeout_ms: 30
    nodes:                    # eds: null -> the built-in CiA 406 object dictionary
      - {joint: rotation, node_id: 1, counts_per_rev: 65536, revolutions: 4096, gear_ratio: 4.0}
      - {joint: lift, node_id: 2, counts_per_metre: 100000, cylinder: {a: 0.6, b: 1.2, length_at_zero: 0.7}}
      - {joint: tilt, node_id: 3, counts_per_rev: 65536, revolutions: 4096, direction: -1}
      - {joint: wrist1, node_id: 4, counts_per_rev: 65536, revolutions: 4096}
      - {joint: wrist2, node_id: 5, counts_per_rev: 65536, revolutions: 4096}
      - {joint: wrist3, node_id: 6, counts_per_rev: 65536, wrap: continuous}

sources:
  slam:                       # eye-in-hand stereo VO: camera pose in the VO start frame
    timeout_ms: 200
    max_deviation_m: 0.25
    driver:
      type: stereo_vo
      camera:
        type: zed                # ZED over UVC (side-by-side frames)
        device: /dev/video0
        resolution: 672x376      # per eye: 672x376, 1280x720, 1920x1080, 2208x1242
        fps: 30
        calibration_file: /etc/hdlr-gateway/SN10027281.conf   # the camera's factory calibration
      backend:
        type: opencv             # or orbslam3 (GPL-3.0 extra; needs `vocabulary:`)
        features: 1000
      markers:                   # ArUco: the tool tip and the objects of interest (P-V)
        dictionary: DICT_4X4_50
        refinement: apriltag
        size_m: 0.10
        tool_id: 0
        ooi_ids: [1, 2, 3]
        average_frames: 10
    extrinsics:               # replace by `file: <calibration>.yaml` after calibrating
      T_base_world: {position: [4.58256, -0.069544, 0.888479], quaternion: [0.20450822, -0.67825219, 0.67802177, -0.19605313]}
      T_tcp_sensor: {position: [0.0, 0.05, 0.02], quaternion: [0.70707806, 0.00883872, 0.00176774, 0.70707806]}
      epsilon_calib: 0.03
  marker:                     # eye-to-hand tracker: rigid-body pose in the mocap frame
    timeout_ms: 100
    max_deviation_m: 0.25
    max_quality: 0.005        # Motive mean marker error [m]
    driver:
      type: natnet
      server_address: 192.168.1.10   # the Motive PC on the lab LAN
      local_address: 192.168.1.2     # this machine's address on that LAN
      command_port: 1510
      data_port: 1511
      rigid_body: boom_tip           # Motive's name of the rigid body on the boom tip
      multicast: false               # unicast, as Motive is set up in the lab
    extrinsics:
      T_base_world: {position: [6.0, -3.0, 0.0], quaternion: [0.70710678, 0.70710678, 0.0, 0.0]}
      T_tcp_sensor: {position: [0.1, 0.0, 0.0], quaternion: [0.98877108, 0.0, 0.0, 0.14943813]}
      epsilon_calib: 0.01

valves:                       # proportional valve controller on Modbus TCP
  rate_hz: 200
  command_timeout_ms: 50
  driver:
    type: modbus_valves
    host: 192.168.1.20
    port: 502
    unit_id: 1
    rate_hz: 200
    request_timeout_ms: 50
    heartbeat_address: 0      # comms watchdog register, incremented every cycle
    enable_address: 1
    enable_value: 1
    channels:                 # holding registers, ±10000 = ±100 %
      - {address: 2, full_scale: 10000, joint: rotation}
      - {address: 3, full_scale: 10000, joint: lift}
      - {address: 4, full_scale: 10000, joint: tilt}
      - {address: 5, full_scale: 10000, joint: wrist1}
      - {address: 6, full_scale: 10000, joint: wrist2}
      - {address: 7, full_scale: 10000, joint: wrist3}
    status: {address: 16, count: 3}

pipeline:
  preferred_source: marker
  controller: {kp: 2.0, max_command: 0.6, deadband_compensation: 0.06, goto_tolerance: 0.002}
