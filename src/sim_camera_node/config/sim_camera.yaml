/sim_camera:
  ros__parameters:
    # The simulated vehicle's capture log (`recon vehicle-sim --capture-log FILE`); required.
    capture_log: out/graph/capture_log.jsonl
    # The scene the photos are rendered in, cropped like the simulation lab and `make demo`
    # crop it: a CityJSON file (the bundled Den Haag model) or a procedural FAMILY_SEED.
    scene_path: src/recon_core/recon_core/data/DenHaag_01.city.json.zip
    crop_size: 80.0
    # How often the log is read for new photos (s).
    poll_period_s: 0.2
    # image_raw, camera_info and pose are published under this prefix.
    topic_prefix: /inflight/camera
