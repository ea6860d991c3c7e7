# hdlr-gateway: embedded simulation of a HIAB033-like crane with a 3-DOF wrist
# (docs/methods.md §1), about 5 m reach.  `hdlr-gateway run` uses this file when no --config
# is given.  Every key is documented in README.md ("Configuration").
machine: sim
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
  listen: ["tcp/127.0.0.1:7447"]
  connect: []
  multicast_scouting: false
  rates_hz: {joints: 50, tcp/kinematic: 50, tcp/slam: 50, tcp/marker: 50, health: 2}

kinematics:                  # standard DH: Rz(theta) Tz(d) Tx(a) Rx(alpha); rad, m
  joints:
    - {name: rotation, type: revolute, alpha: 1.5707963267948966, a: 0.2, d: 1.0, lower: -2.8, upper: 2.8}
    - {name: lift,     type: revolute, alpha: 0.0,                a: 2.5,         lower: -0.35, upper: 1.3}
    - {name: tilt,     type: revolute, alpha: 1.5707963267948966, a: 0.3, offset: 1.5707963267948966, lower: -2.4, upper: 0.6}
    - {name: wrist1,   type: revolute, alpha: 1.5707963267948966, d: 2.0, lower: -3.14159, upper: 3.14159}
    - {name: wrist2,   type: revolute, alpha: -1.5707963267948966,         lower: -2.0, upper: 2.0}
    - {name: wrist3,   type: revolute, alpha: 0.0,                d: 0.15, lower: -3.14159, upper: 3.14159}

encoders:                     # CiA 406 encoders over CANopen (python-can socketcand -> the simulated bus)
  timeout_ms: 50
  driver:
    type: canopen_encoders
    bus: {interface: socketcand, channel: can0, host: 127.0.0.1, port: 29536}
    tpdo: {mode: event_timer, event_timer_ms: 4}
    heartbeat_ms: 100
    heartbeat_timeout_ms: 300
    pdo_timeout_ms: 30
    nodes: &can_nodes
      - {joint: rotation, node_id: 1, counts_per_rev: 16384, revolutions: 4096, gear_ratio: 4.0}
      - {joint: lift, node_id: 2, counts_per_metre: 100000, offset: -1.0, cylinder: {a: 0.6, b: 1.2, length_at_zero: 0.7}}
      - {joint: tilt, node_id: 3, counts_per_rev: 16384, revolutions: 4096, direction: -1}
      - {joint: wrist1, node_id: 4, counts_per_rev: 16384, revolutions: 4096}
      - {joint: wrist2, node_id: 5, counts_per_rev: 16384, revolutions: 4096}
      - {joint: wrist3, node_id: 6, counts_per_rev: 16384, wrap: continuous}

sources:
  slam:                       # eye-in-hand stereo VO: camera pose in the VO start frame
    # The rendered camera with VO and markers gets ~10 of its 20 fps on a busy 2-core host,
    # each pose 60-175 ms old on arrival (p50-p90; 350 ms at most): at 200 ms every second
    # pose went stale before the next one and the source dropped out of FUSED every few
    # seconds.  config/hiab033.yaml (a ZED at 30 fps on its own core) keeps 200 ms.
    timeout_ms: 350
    hold_ms: 500              # its gaps reach 0.5 s: it stands in (moved by the encoders) for that long
    max_deviation_m: 0.25
    driver:                   # the stereo VO on the synthetic stereo camera (sim_drivers/sim_stereo_vo.py)
      type: stereo_vo
      camera:
        type: sim
        width: 672            # the ZED at VGA: 672x376 per eye, fx 350 px, 12 cm baseline
        height: 376
        fps: 20
        preset: easy          # or hard: blur, exposure changes, left/right gain mismatch, noise
        seed: 1
        tool_marker_id: 0     # markers.tool_id below
      backend:
        type: opencv          # or orbslam3 (GPL-3.0; needs `vocabulary:`, see README)
        features: 500
      markers:                # the tool tip's marker and the OOI markers on the wall (P-V)
        dictionary: DICT_4X4_50
        refinement: edge      # the rendered images are linear: 5x more accurate than apriltag, 40 % cheaper (README)
        tool_id: 0
        ooi_ids: [1, 2, 3]    # the simulated wall's markers (camera ooi_markers)
        size_m: 0.25
        sizes_m: {0: 0.04}    # the tool tip's marker
        average_frames: 10
        every_n_frames: 2
    extrinsics:
      T_base_world: {position: [4.58256, -0.069544, 0.888479], quaternion: [0.20450822, -0.67825219, 0.67802177, -0.19605313]}
      T_tcp_sensor: {position: [0.0, 0.05, 0.02], quaternion: [0.70707806, 0.00883872, 0.00176774, 0.70707806]}
      epsilon_calib: 0.03
  marker:                     # eye-to-hand tracker: rigid-body pose in the mocap frame
    timeout_ms: 100
    max_deviation_m: 0.25
    max_quality: 0.005        # Motive mean marker error [m]
    driver:                   # OptiTrack Motive over NatNet: here the simulated Motive of sim.natnet
      type: natnet
      server_address: 127.0.0.1
      local_address: 127.0.0.1
      command_port: 1510      # = sim.natnet.command_port
      data_port: 1511         # multicast only
      rigid_body: boom_tip    # Motive's name (or its streaming id) = sim.natnet.rigid_body_name
      multicast: false
      frame_timeout_ms: 500   # FAULT when no frame arrives for this long; CONNECT again
    extrinsics:
      T_base_world: {position: [6.0, -3.0, 0.0], quaternion: [0.70710678, 0.70710678, 0.0, 0.0]}
      T_tcp_sensor: {position: [0.1, 0.0, 0.0], quaternion: [0.98877108, 0.0, 0.0, 0.14943813]}
      epsilon_calib: 0.01

valves:                       # Modbus TCP valve controller (pymodbus client -> the simulated controller)
  rate_hz: 200
  command_timeout_ms: 50
  driver:
    type: modbus_valves
    host: 127.0.0.1
    port: 1502
    unit_id: 1
    rate_hz: 200
    request_timeout_ms: 50
    heartbeat_address: 0
    enable_address: 1
    enable_value: 1
    channels:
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

sim:
  embedded: true
  shm_name: hdlr-sim-boom1
  rate_hz: 500
  truth_rate_hz: 50
  can: {port: 29536, channel: can0, nodes: *can_nodes}
  valve_controller: {watchdog_timeout_ms: 100, apply_rate_hz: 500, latch_after_watchdog: true, reject_exception_code: 4}
  seed: 0
  T_base_vo: {position: [4.58256, -0.069544, 0.888479], quaternion: [0.20450822, -0.67825219, 0.67802177, -0.19605313]}
  T_base_mocap: {position: [6.0, -3.0, 0.0], quaternion: [0.70710678, 0.70710678, 0.0, 0.0]}  # OptiTrack is y-up
  natnet:                     # the simulated OptiTrack Motive (sim_drivers/natnet_server.py)
    address: 127.0.0.1
    command_port: 1510
    data_port: 1511
    natnet_version: "4.1"     # "3.0" (Motive 2.x) or "4.1" (Motive 3.x)
    rate_hz: 120
    rigid_body_id: 1
    rigid_body_name: boom_tip
    position_noise_m: 0.0005
    orientation_noise_deg: 0.05
    mean_error_m: 0.0005      # Motive's mean marker error [m] reported per frame
    latency_ms: 5             # camera exposure to transmit
    occlusion_probability: 0.0
    occlusion_frames: 3
    invalid_probability: 0.0
    drop_probability: 0.0
    malformed_probability: 0.0
    seed: 2
  plant:                      # the truth differs from the kinematics above (sim_drivers/plant.py)
    dh_errors:
      - {alpha: 0.002, a: 0.004, theta: -0.003, d: 0.006}
      - {alpha: 0.0015, a: 0.008, theta: 0.005, d: -0.003}
      - {alpha: -0.004, a: -0.003, theta: -0.006, d: 0.005}
      - {alpha: 0.003, a: 0.002, theta: 0.004, d: -0.002}
      - {alpha: -0.002, a: -0.001, theta: 0.003, d: 0.002}
      - {alpha: 0.001, a: 0.001, theta: -0.005, d: 0.003}
    actuators:
      - {max_speed: 0.25, deadband: 0.06, time_constant_s: 0.2, backlash: 0.003}
      - {max_speed: 0.2, deadband: 0.05, time_constant_s: 0.2}
      - {max_speed: 0.25, deadband: 0.05, time_constant_s: 0.15, backlash: 0.001}
      - {max_speed: 0.5, deadband: 0.08, time_constant_s: 0.1, backlash: 0.002}
      - {max_speed: 0.5, deadband: 0.08, time_constant_s: 0.1, backlash: 0.002}
      - {max_speed: 0.5, deadband: 0.08, time_constant_s: 0.1, backlash: 0.002}
    bending: {compliance_lift: 4.0e-07, compliance_tilt: 4.0e-07, boom_mass_kg: 400.0, payload_kg: 100.0}
    q_initial: [0.0, 0.3, -0.8, 0.0, 0.5, 0.0]
    T_tcp_cam: {position: [0.0, 0.05, 0.02], quaternion: [0.70707806, 0.00883872, 0.00176774, 0.70707806]}
    T_tcp_rb: {position: [0.1, 0.0, 0.0], quaternion: [0.98877108, 0.0, 0.0, 0.14943813]}
    T_tcp_tool: {position: [0.0, 0.0, 0.25], quaternion: [1.0, 0.0, 0.0, 0.0]}
    script:
      centre: [0.0, 0.3, -0.8, 0.0, 0.5, 0.0]
      amplitude: [0.6, 0.25, 0.4, 0.5, 0.4, 0.6]
      period_s: [40.0, 25.0, 30.0, 20.0, 18.0, 15.0]
