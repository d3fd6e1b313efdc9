/mission_bridge:
  ros__parameters:
    # MAVLink endpoint as a MAVSDK connection URL. PX4 SITL and `recon vehicle-sim` send to
    # UDP 14540 on this machine; a telemetry radio is e.g. serial:///dev/ttyUSB0:57600.
    mavlink_endpoint: udpin://0.0.0.0:14540
    # Seconds to wait for a heartbeat per attempt, attempts after the first, first backoff (s,
    # doubled per attempt).
    connect_timeout_s: 10.0
    link_retries: 3
    retry_backoff_s: 1.0
    # Configure and activate on start-up; false = drive the lifecycle yourself
    # (ros2 lifecycle set /mission_bridge configure | activate).
    autostart: false
    # Geodetic origin of the map frame (deg, deg, m above mean sea level, as the vehicle
    # reports altitudes); all zero = take it from /proxy/mesh.
    origin_latitude: 0.0
    origin_longitude: 0.0
    origin_altitude: 0.0
    # Take-off point in map metres: mission altitudes are relative to its z.
    home: [0.0, 0.0, 0.0]
    # Cruise speed (m/s), sent as the mission's first item.
    speed: 8.0
    # Validation before upload: altitude band (map z, m), clearance from the proxy (m),
    # geofence polygon (flat x0, y0, x1, y1, ... in map metres; fewer than 3 points = none).
    min_altitude: 20.0
    max_altitude: 120.0
    # true: the band counts height above the proxy's ground under each viewpoint (AGL).
    altitude_above_ground: false
    min_distance_to_proxy: 8.0
    geofence: [0.0]
    # Most MAVLink items per mission and longest leg between viewpoints (m).
    max_items: 2000
    max_leg_m: 500.0
    # Where each validated mission is exported (QGC .plan, KML, COLMAP, CSV); empty = nowhere.
    export_dir: ""
    # Autopilot firmware: px4 | ardupilot | generic. It changes the mission (ArduPilot: home as
    # item 0, which it never flies) and the QGC .plan export; anything else stops the node.
    firmware: px4
    telemetry_rate_hz: 2.0
    # Geoid grid (a file, or a name looked for in PROJ's data folders): ~/navsat altitudes are
    # above the WGS84 ellipsoid as NavSatFix defines, the vehicle's above mean sea level.
    # EGM96 from PROJ's data package (proj-data), which scripts/bootstrap fetches when missing.
    geoid_grid: egm96_15.gtx
    # A mission not finished (landed) within this many seconds fails.
    mission_timeout_s: 3600.0
    # In flight, a lost link is waited for this long (s) while the vehicle flies on; feedback
    # reports link_lost_s, and monitoring resumes when the link returns. Longer: LINK_LOST.
    link_loss_timeout_s: 60.0
    # In-flight re-planning (a goal's replan_every): the ReplanMission server asked for the rest
    # of the mission, the time it is given (s, its tour included; the vehicle holds
    # meanwhile), and how long an answer is waited for before the old mission is resumed (s).
    replan_action: /view_planner/replan
    replan_time_limit_s: 20.0
    replan_timeout_s: 120.0
