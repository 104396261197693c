# pdtm_ros: the seed paper's test as written (McClamroch, Serakos & Hanson, "Pseudo dynamic test method
# for inelastic building response"): the same two-story Q-hyst building, actuators, AC and instruments as
# config/two_story_qhyst.yaml, with the paper's PDTC. What differs from that default, and why:
#   pdtc.damping_ratio: 0.0   the paper's PDTC integrates eq. (2), M x'' + F(x) = -M z'', which has no
#                             viscous term; the default adds 5 % Rayleigh damping to the PsD equation
#                             (usual practice, it damps the higher modes and the noise), and with it the
#                             error variance saturates instead of growing with the test's duration.
#   pdtc.integrator           explicit Newmark (gamma = 1/2, beta = 0), the paper's Ref. 9 (as the default).
# Everything else as shipped (the specimen keeps its own, physical, 2 % damping: a real building has it).
# `pdtm study error-growth config/paper_two_story.yaml` measures the paper's claim; README "Fidelity".
/**:
  ros__parameters:
    servo_rate_hz: 1024.0      # AC servo loop and DAQ rate, Hz
    time_step: 0.01            # T_e, earthquake time per PsD step, s
    ramp_time: 0.0625          # lab time to ramp to each new command, s (64 servo periods)
    hold_time: 0.09375         # lab time to hold before the DAQ is read, s (96 servo periods)
    ramp_shape: cosine         # cosine (smooth, zero end velocity) | linear
    ac_mode: realistic         # realistic (servo loop) | ideal (command imposed exactly)
    heartbeat_timeout: 2.0     # s without a peer's heartbeat (every node beats at 10 Hz) before the AC trips / the PDTC pauses
pdtc:
  ros__parameters:
    integrator: explicit_newmark   # explicit_newmark | alpha_os | alpha_os_tp (OpenSees AlphaOS / AlphaOS_TP)
    alpha: 0.6666666666666666      # alpha-OS only, in [2/3, 1]
    mass: [30000.0, 30000.0]       # numerical floor masses, kg
    story_stiffness: [24.0e+6, 18.0e+6]  # PDTC's estimate of the initial story stiffnesses, N/m
    damping_ratio: 0.0             # numerical viscous damping of the PsD equation: none, as eq. (2) (default 0.05)
    damping_kind: rayleigh         # rayleigh (modes 1 and n) | modal
    motion:
      source: el_centro            # el_centro | kanai_tajimi | path to .AT2 / .csv / .txt
      component: "180"
      scale: 1.0
      duration: 20.0               # s of the record to test (0 = all of it); the strong motion is in 0-20 s
actuator_controller:
  ros__parameters:
    gd: [30.0, 30.0]               # displacement gain G^d, A/m
    kh: [1.2e+9, 1.2e+9]           # Kh of the actuators driven (data sheet), N/m: for the condition (5) check
    gf: [7.0e-8, 7.0e-8]           # force gain G^f, A/N  (Kh*Gf = 84 A/m > Gd: condition 5, margin 2.8)
    limits:                        # interlocks, per actuator: beyond one, the AC trips and holds
      displacement: [0.2, 0.2]     # |x| measured, m: 80 % of the 0.25 m half stroke (this test: 38 mm)
      force: [8.0e+5, 8.0e+5]      # |f| load cell, N: 80 % of the 1 MN capacity (this test: 197 kN)
      tracking_error: [5.0e-3, 5.0e-3]  # |d - x|, m: below the stories' yield drift, 6.1 mm (this test: 1.3 mm)
      current: [0.08, 0.08]        # |u| AC output, A: 80 % of the 0.1 A rated current (this test: 0.031 A)
    trip_ramp_time: 0.125          # after a trip the target ramps to the last completed step's command in this time, s
    watchdog:                      # trip instead of carrying on; the defaults ride out the machine's 250 ms stalls
      daq_periods: 1024            # real clock: no DAQ sample for this many servo periods (1 s)
      command_timeout: 1.0         # real clock: the next step's command this late, s
      # peers: [building, hydraulic_actuators, pdtc]  # heartbeats watched, both clocks (/**.heartbeat_timeout);
                                   # left out: every node heard from, or on the AC's topics, at the test's start but the recorder
hydraulic_actuators:
  ros__parameters:
    kh: [1.2e+9, 1.2e+9]           # hydraulic stiffness K_h, N/m (29x the building's largest, 4.2e7)
    kq: [3.0, 3.0]                 # current influence K_q, (m/s)/A
    u_max: [0.1, 0.1]              # rated servo-valve current, A
    valve_tau: [0.002, 0.002]      # servo-valve lag, s
    leakage: [1.0e-10, 1.0e-10]    # piston leakage, (m/s)/N
    f_max: [1.0e+6, 1.0e+6]        # force capacity, N
    stroke: [0.25, 0.25]           # half stroke, m
building:
  ros__parameters:
    mass: [30000.0, 30000.0]       # physical floor masses of the specimen, kg
    story_stiffness: [24.0e+6, 18.0e+6]  # initial story stiffness, N/m
    yield_force: [150.0e+3, 110.0e+3]    # story yield shear, N
    post_yield_ratio: [0.05, 0.05]
    hysteresis: [qhyst, qhyst]     # elastic | bilinear | qhyst, per story
    damping_ratio: 0.02            # the specimen's own (physical) damping
    noise_seed: 1
    displacement:
      sigma: [5.0e-6, 5.0e-6]      # transducer noise, m
      bias: [0.0, 0.0]
      range: [0.25, 0.25]          # +/- full scale, m
      bits: 18
    force:
      sigma: [200.0, 200.0]        # load-cell noise, N
      bias: [0.0, 0.0]
      range: [1.0e+6, 1.0e+6]      # +/- full scale, N
      bits: 18
recorder:
  ros__parameters: {}
    # topics: [/daq/measurement]    # record only some topics (and /pdtc/state, /pdtc/status,
                                    # /building/true_state, /pdtm/test_parameters: the result and
                                    # pdtm analyze need them); left out = every rig topic
hardware_bridge:
  ros__parameters:
    link: tcp                      # tcp | udp: the link to a lab device (pdtm rig --plant bridge, docs/hardware.md)
    host: 127.0.0.1                # the device's address
