# Example site (README "A site of several machines"): machine m2, a light simulated machine: the in-process mock
# drivers (sim_encoders, sim_camera, sim_marker, sim_valves) need no ports, so any number run on one host
# It connects to the site's router (config/site/router.json5, `hdlr-gateway router`) as a
# Zenoh peer that listens nowhere, so every client reaches it through the router and the
# router's access control.  Its Zenoh user is `gateway` (config/site/users.txt): change the
# passwords before using this anywhere but on one host.
machine: m2
boom: boom1
loop: {rate_hz: 500, sched_fifo_priority: null, lock_memory: false}
# several simulated machines share this host's cores: a child starved for half a second, or
# slow to import at start, is not a hung one here (on a machine of its own keep the defaults:
# heartbeat_timeout_ms 500, startup_grace_ms 15000)
processes: {camera_process: false, heartbeat_timeout_ms: 2000, startup_grace_ms: 60000}
zenoh:
  mode: peer
  listen: []
  connect: ['tcp/127.0.0.1:7447']
  multicast_scouting: false
  rates_hz: {joints: 20, tcp/kinematic: 10, tcp/slam: 10, tcp/marker: 10, tcp/fused: 10, fusion: 5, health: 2}
  settings:
    transport/auth/usrpwd: {user: gateway, password: gateway-secret}
    connect/timeout_ms: 1000
    connect/exit_on_failure: false
    connect/retry: {period_init_ms: 250, period_max_ms: 2000, period_increase_factor: 2}
kinematics:
  joints:
  - {name: rotation, type: revolute, alpha: 1.5707963267948966, a: 0.2, d: 1.0, lower: -2.8, upper: 2.8}
  - {name: lift, type: revolute, alpha: 0.0, a: 2.5, lower: -0.35, upper: 1.3}
  - {name: tilt, type: revolute, alpha: 1.5707963267948966, a: 0.3, offset: 1.5707963267948966, lower: -2.4, upper: 0.6}
  - {name: wrist1, type: revolute, alpha: 1.5707963267948966, d: 2.0, lower: -3.14159, upper: 3.14159}
  - {name: wrist2, type: revolute, alpha: -1.5707963267948966, lower: -2.0, upper: 2.0}
  - {name: wrist3, type: revolute, alpha: 0.0, d: 0.15, lower: -3.14159, upper: 3.14159}
encoders:
  timeout_ms: 100
  driver: {type: sim_encoders, rate_hz: 100, seed: 20}
sources:
  slam:
    timeout_ms: 200
    max_deviation_m: 0.25
    driver: {type: sim_camera, rate_hz: 20, seed: 20}
    extrinsics:
      T_base_world:
        position: [4.58256, -0.069544, 0.888479]
        quaternion: [0.20450822, -0.67825219, 0.67802177, -0.19605313]
      T_tcp_sensor:
        position: [0.0, 0.05, 0.02]
        quaternion: [0.70707806, 0.00883872, 0.00176774, 0.70707806]
      epsilon_calib: 0.03
  marker:
    timeout_ms: 200
    max_deviation_m: 0.25
    max_quality: 0.005
    driver: {type: sim_marker, rate_hz: 40, position_noise_m: 0.0005, orientation_noise_deg: 0.05, latency_ms: 5, seed: 21}
    extrinsics:
      T_base_world:
        position: [6.0, -3.0, 0.0]
        quaternion: [0.70710678, 0.70710678, 0.0, 0.0]
      T_tcp_sensor:
        position: [0.1, 0.0, 0.0]
        quaternion: [0.98877108, 0.0, 0.0, 0.14943813]
      epsilon_calib: 0.01
valves:
  rate_hz: 100
  command_timeout_ms: 100
  driver: {type: sim_valves, rate_hz: 100}
pipeline:
  preferred_source: marker
  controller: {kp: 2.0, max_command: 0.6, deadband_compensation: 0.06, goto_tolerance: 0.002}
sim:
  embedded: true
  T_base_vo:
    position: [4.58256, -0.069544, 0.888479]
    quaternion: [0.20450822, -0.67825219, 0.67802177, -0.19605313]
  T_base_mocap:
    position: [6.0, -3.0, 0.0]
    quaternion: [0.70710678, 0.70710678, 0.0, 0.0]
  plant:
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
    T_tcp_cam:
      position: [0.0, 0.05, 0.02]
      quaternion: [0.70707806, 0.00883872, 0.00176774, 0.70707806]
    T_tcp_rb:
      position: [0.1, 0.0, 0.0]
      quaternion: [0.98877108, 0.0, 0.0, 0.14943813]
    T_tcp_tool:
      position: [0.0, 0.0, 0.25]
      quaternion: [1.0, 0.0, 0.0, 0.0]
    script:
      centre: [0.0, 0.3, -0.8, 0.0, 0.5, 0.0]
      amplitude: [0.6, 0.25, 0.4, 0.5, 0.4, 0.6]
      period_s: [40.0, 25.0, 30.0, 20.0, 18.0, 15.0]
  shm_name: hdlr-sim-m2
  rate_hz: 200
  truth_rate_hz: 10
  seed: 20
