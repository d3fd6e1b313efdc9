# The whole graph in one ROS 2 parameters file. `recon graph --config config/graph.yaml`
# starts every node in /recon_graph/nodes as its own process with this file; each node reads
# its own section. Paths are relative to the working directory (the repository root).
/recon_graph:
  ros__parameters:
    domain_id: 42
    localhost_only: true
    log_dir: out/graph/logs
    nodes: [proxy_builder, recon_predictor, view_planner, mission_bridge]

/proxy_builder:
  ros__parameters:
    source: file
    # The bundled Den Haag model (recon_core/data); any mesh, CityJSON or GeoJSON file works.
    source_path: src/recon_core/recon_core/data/DenHaag_01.city.json.zip
    crop_size: 200.0
    sample_spacing: 2.0

/recon_predictor:
  ros__parameters:
    max_range: 120.0
    max_points: 200000
    max_views: 5000

/view_planner:
  ros__parameters:
    default_predictor: smith
    sample_spacing: 3.0
    planner_parameters: |
      iterative: {time_limit_s: 540.0}
    flight_altitude: 60.0
    front_overlap: 0.7
    side_overlap: 0.6
    min_altitude: 20.0
    max_altitude: 120.0
    min_distance_to_proxy: 8.0
    speed: 8.0
    # The bridge's max_items and geofence below: plans stay within one mission it accepts.
    max_mission_items: 6000
    max_leg_m: 500.0
    geofence: [-400.0, -400.0, 400.0, -400.0, 400.0, 400.0, -400.0, 400.0]

/mission_bridge:
  ros__parameters:
    # MAVLink endpoint (MAVSDK URL). PX4 SITL and `recon vehicle-sim` send to UDP 14540.
    mavlink_endpoint: udpin://0.0.0.0:14540
    connect_timeout_s: 10.0
    link_retries: 3
    retry_backoff_s: 1.0
    # Configure and activate on start-up (otherwise drive the lifecycle yourself).
    autostart: true
    # Map origin: all zero = take it from /proxy/mesh.
    origin_latitude: 0.0
    origin_longitude: 0.0
    origin_altitude: 0.0
    home: [0.0, 0.0, 0.0]
    speed: 8.0
    min_altitude: 20.0
    max_altitude: 120.0
    min_distance_to_proxy: 8.0
    # Geofence polygon as flat x0, y0, x1, y1, ... in map metres.
    geofence: [-400.0, -400.0, 400.0, -400.0, 400.0, 400.0, -400.0, 400.0]
    max_items: 6000
    max_leg_m: 500.0
    export_dir: out/graph/mission
    firmware: px4

# A SIMULATION FAKE of the drone's camera driver (src/sim_camera_node): renders the simulated
# vehicle's photos (`recon vehicle-sim --capture-log FILE`) in the scene model and publishes
# them on /inflight/camera/*. Add sim_camera to the nodes above, and uncomment, to use it.
#/sim_camera:
#  ros__parameters:
#    capture_log: out/graph/capture_log.jsonl
#    scene_path: src/recon_core/recon_core/data/DenHaag_01.city.json.zip
#    crop_size: 80.0
#    poll_period_s: 0.2
#    topic_prefix: /inflight/camera
