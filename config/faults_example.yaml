# A fault plan for `pdtm rehearse config/two_story_qhyst.yaml --faults config/faults_example.yaml`
# (real clock). Times are s of lab time since the test started; see pdtm_ros/core/faults.py.
seed: 0
faults:
  - {kind: jitter, topic: /daq/measurement, sigma: 0.0005}            # DAQ network jitter, 0.5 ms
  - {kind: drop, topic: /ac/valve_current, rate: 0.01, start: 5.0}    # 1 % of valve commands lost
  - {kind: sensor, channel: force, floor: 1, mode: spike, value: 50000.0, rate: 0.5, start: 10.0}
  - {kind: sensor, channel: displacement, floor: 2, mode: stuck, start: 20.0, end: 21.0}
  - {kind: actuator, floor: 1, mode: capacity, value: 150000.0, start: 30.0}
