# Demo scenario (none): the sample bag replayed by replay_node through lidar_node -> fusion_node -> evaluator_node.
# Everything else keeps the defaults of config/<node>.yaml (the paper's protocol: SBN 500 000 events, MDES,
# classical backbone). Used by scripts/demo.sh and the end-to-end test; load with --params-file.
fusion_node:
  ros__parameters:
    use_sim_time: true          # the recording's time from replay_node's /clock
    stream_reliability: "reliable"   # lossless from replay_node (a live driver: best_effort, the default)
    fusion.method: "none"
    rate_hz: 0.0                # requests come from evaluator_node, one per ground-truth frame
    request_queue: 64           # keep every request while inference is slower than the recording ...
    scan_buffer: 64             # ... and the scans those late requests need
    wait_for_events_ms: 2000.0
    scan_wait_ms: 2000.0        # serve with the scan taken at t_d when one is on its way (deterministic)
lidar_node:
  ros__parameters:
    use_sim_time: true
    stream_reliability: "reliable"
evaluator_node:
  ros__parameters:
    use_sim_time: true
    evaluator.request_at_gt: true
    evaluator.summary_every: 10
    evaluator.label: "none"
replay_node:
  ros__parameters:
    replay.rate: 1.0
    replay.queue_depth: 0       # keep all: the reliable subscribers above lose nothing, even on a loaded machine
    replay.start_delay_s: 0.5
    # fusion_node and lidar_node on the streams and camera infos, evaluator_node on the ground truth
    replay.wait_for_subscribers: ["/events/left", "/events/right", "/lidar/points", "/camera/left/camera_info:2",
                                  "/camera/right/camera_info:2", "/tf_static", "/disparity/gt"]
