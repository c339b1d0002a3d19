# verifier_node parameters (docs/ROS_INTERFACE.md has the full table; `ros2 param describe` shows each range).
#   ros2 run dpcr_ros verifier_node --ros-args --params-file $(ros2 pkg prefix dpcr_ros)/share/dpcr_ros/config/verifier.yaml
# Parameters marked (run time) can be changed while the node runs; all others are read at start-up.
/**:
  ros__parameters:
    # Base configuration of FPFH / SC2 / SVC: indoor (RGB-D fragments, 5 cm voxel) or outdoor (LiDAR, 30 cm).
    preset: indoor
    # decision (the KPConv decision model) | inlier_count | icp_fitness | chamfer | lio_sam_fitness |
    # kiss_slam_overlap (the loop checks of LIO-SAM and KISS-SLAM, ICP first: slow, for comparison).
    # inlier_count scores FPFH correspondences; with given hypotheses the node computes them for it (adds the
    # FPFH time to latency_features_s / latency_matching_s).
    scorer: decision
    # Decision model checkpoint; empty = the preset's model shipped in the package (dpcr_ros/weights/:
    # decision_kpcnn.pt indoor, decision_kpcnn_outdoor.pt outdoor; MODEL_CARD.md).
    model_path: ""
    # If the model cannot be loaded: empty = the node runs and refuses every pair with an ERROR status naming the
    # path; or a baseline (one of the scorers above) to verify with instead (WARN status).
    fallback_scorer: ""
    # cpu | cuda (falls back to cpu, with a warning, when torch sees no GPU).
    device: cpu
    # Algorithm 1's m: hypotheses kept after SVC and scored; 0 = the preset's (100). (run time)
    max_kept: 0
    # Algorithm 1's early stop (decision model only; baselines score all m). The walk stops at the first score above
    # max(score_threshold, accept threshold), so an early stop is always an accept; 0 = at the accept threshold.
    # (run time)
    score_threshold: 0.0
    # accepted = selected score >= this: a probability for the decision model; for baselines their own units
    # (inlier count, ICP fitness in [0, 1], chamfer = -mean distance in m, -LIO-SAM fitness m^2, KISS-SLAM overlap).
    # 0 = the scorer's own: the model checkpoint's accept_threshold (every shipped model stores the one that accepts
    # at most 1 % of the wrong hypotheses of its calibration split; MODEL_CARD.md), 0.5 for a checkpoint that stores
    # none; LIO-SAM's gate -0.3 (fitness <= 0.3 m^2), KISS-SLAM's 0.4. Set a value to accept more or less. (run time)
    accept_threshold: 0.0
    # Voxel grid edge in metres (features, SVC, scoring); 0 = the preset's (0.05 indoor, 0.30 outdoor).
    voxel_size: 0.0
    # Merged-cloud scale for the decision model; 0 = the checkpoint's own (leave it: each shipped model is trained
    # at its scale, the outdoor one for LiDAR).
    scale: 0.0
    # Publish merged_cloud (selected transform applied; tag 1 = source, 0 = target) for RViz. (run time)
    publish_merged_cloud: false
    # Refuse pairs older than now minus this many seconds (use_sim_time aware); 0 = off. (run time)
    stale_stamp_limit: 0.0
    # Synchronised pairs waiting for the worker; the oldest is dropped (and reported) when full.
    pending_queue_size: 2
    # Seconds between periodic status messages on /diagnostics (inputs, synchroniser drops, model).
    diagnostics_period: 1.0

    log:
      # Seconds: a repeated warning (pairs dropped from the pending queue or refused for the same reason,
      # synchroniser drops) is logged at most once per period, with the count held back; /diagnostics counts all.
      throttle_period: 2.0

    refinement:
      # Refine the selected hypothesis (coarse-to-fine point-to-plane ICP), score the refined transform with the
      # same scorer, publish it with its own score when SVC checked it (both viewpoints given) and it scores >= the
      # selection's minus score_margin. It never accepts a pair the selection's score did not (MODEL_CARD.md,
      # "Refinement"). The unrefined selection stays in the diagnostics.
      enabled: true
      score_margin: 0.05
      # false: publish a refinement also when SVC did not run (no viewpoints); ICP then may slide low-overlap clouds
      # into more overlap than they have.
      require_svc: true
      # true: a published refinement's score alone may accept a pair (ICP pulls even false loops into agreement).
      lifts_accept: false

    hypotheses:
      # true: no hypotheses topic; FPFH + SC2 generate them inside the node (a complete global registration node).
      generate: false
      # At most this many poses of a PoseArray are used, the best-ranked first.
      max_count: 2000

    sync:
      # Seconds by which the stamps of source, target and hypotheses may differ; 0 = exact.
      slop: 0.0
      # Messages queued per input while waiting for partners.
      queue_size: 5

    target:
      # Reuse the last target cloud (a map) for every source. A map published transient_local needs
      # qos_overrides./target_cloud.subscription.durability: transient_local (and reliability: reliable).
      latched: false

    frames:
      # Expected frame_id of the clouds; empty = any. The hypotheses must be in the target cloud's frame.
      source: ""
      target: ""

    svc:
      # Sight-view constraint; needs both viewpoints (model none = unknown = SVC off, never guessed).
      enabled: true
      source:
        model: none            # none | pinhole | spherical
        pose: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # sensor in the cloud's frame: x y z qx qy qz qw
        fx: 585.0              # pinhole intrinsics, pixels (defaults: Kinect)
        fy: 585.0
        cx: 320.0
        cy: 240.0
        width: 640
        height: 480
        azimuth_resolution_deg: 1.0    # spherical bins, degrees
        elevation_resolution_deg: 1.0
      target:
        model: none
        pose: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        fx: 585.0
        fy: 585.0
        cx: 320.0
        cy: 240.0
        width: 640
        height: 480
        azimuth_resolution_deg: 1.0
        elevation_resolution_deg: 1.0

    # QoS of the inputs can be overridden (sensor-data QoS by default), e.g.:
    # qos_overrides:
    #   /source_cloud:
    #     subscription:
    #       reliability: reliable
    #       depth: 5
