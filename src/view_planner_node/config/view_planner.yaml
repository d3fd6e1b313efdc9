/view_planner:
  ros__parameters:
    # Predictor (registry name) for goals that leave theirs empty; it runs in-process.
    default_predictor: smith
    # Proxy sample points the plan is scored on, until /proxy/samples brings the graph's own.
    sample_spacing: 2.0
    sample_seed: 0
    # Planner parameters by planner, a YAML mapping; a goal's parameters_yaml overrides them.
    # Names and meanings: `recon plan --help`. A time_limit_s bounds the whole plan, its tour
    # included.
    planner_parameters: |
      smith2018: {max_sweeps: 3}
      zhou2020: {init_spacing: 6.0}
      iterative: {max_iterations: 30, time_limit_s: 540.0}
    # Camera used when a goal leaves its camera empty.
    image_width: 800
    image_height: 600
    hfov_deg: 70.0
    # Defaults for goal fields left at 0 (metres, m/s).
    min_altitude: 20.0
    max_altitude: 120.0
    min_distance_to_proxy: 8.0
    speed: 8.0
    # The band above the terrain under each view instead of above the map origin, as the
    # bridge's altitude_above_ground (give both the same).
    altitude_above_ground: false
    # The oblique grid's defaults (metres, 0..1, degrees); a goal's parameters_yaml overrides
    # them by name. flight_altitude is also where the iterative planner's lawn-mower starts.
    flight_altitude: 60.0
    front_overlap: 0.8
    side_overlap: 0.7
    oblique_pitch_deg: 45.0
    # The tour's time limit (s): its solves and the leg-check rounds between them share it,
    # after ~10 legs per station checked up front (TourConfig.time_limit_s). A cancel
    # interrupts it at once.
    tour_time_limit_s: 0.8
    # Geofence polygon as flat x0, y0, x1, y1, ... in map metres; fewer than 3 points = none.
    geofence: [0.0]
    # A goal that arrives before the first proxy, or while one is being prepared, waits this
    # long for it (s), then answers NO_PROXY.
    proxy_wait_s: 60.0
    # The mission bridge's max_items: an optimising planner's plan over the viewpoints one
    # mission may hold (3 MAVLink items each) is cut down to them, and a larger grid is refused
    # with NO_FEASIBLE_PLAN, since the bridge would refuse it; 0 = no limit.
    max_mission_items: 2000
    # The mission bridge's max_leg_m: a plan with a longer straight leg (the take-off or
    # return legs included) is refused with NO_FEASIBLE_PLAN; 0 = no limit. Read at start:
    # a live change of the bridge's needs a restart here.
    max_leg_m: 500.0
    # The learned predictors run in-process, with the same options as recon_predictor's (give
    # both the same weights): weights file ("" = the shipped model), torch device (cpu, cuda,
    # auto), points per chunk, torch threads (0 = default), fp32, bf16 or auto, and which
    # output `learned` plans with.
    weights: ""
    device: auto
    batch_size: 2048
    threads: 0
    precision: auto
    target: completeness
    # Predictor learned_images (goals that name it): its weights file ("" = the shipped
    # learned_images.pt) and the pre-flight folder (recorded.json and images/00000.png ...)
    # it reads at start-up and again with each new proxy (proxy_builder's stream mode writes
    # one to <work_dir>/preflight); "" = none, and such goals are refused with PREDICTOR_FAILED.
    image_weights: ""
    preflight_dir: ""
    # In-flight re-planning (~/replan, ReplanMission): the time a re-plan gets when the goal
    # gives none (s, its tour included; the vehicle holds meanwhile), and the in-flight photos that join the
    # pre-flight images of learned_images: <prefix>/image_raw and <prefix>/pose with the same
    # stamp ("" = none), at most max_inflight_images held (the oldest go first).
    replan_time_limit_s: 20.0
    inflight_topic_prefix: /inflight/camera
    max_inflight_images: 500
    # A re-plan with learned_images waits up to this long (s) for the photos taken to arrive.
    inflight_wait_s: 10.0
