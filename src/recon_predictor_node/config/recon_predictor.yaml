/recon_predictor:
  ros__parameters:
    # Proxy to load at start-up (mesh, CityJSON or GeoJSON); empty = wait for /proxy/mesh.
    proxy_path: ""
    # Keep a square block of this side (m) around the model centre; 0 = whole model.
    crop_size: 0.0
    # Spacing (m) of the proxy's own sample points, used when a request sends no points.
    sample_spacing: 2.0
    sample_seed: 0
    # Default visibility range (m) when a request sends max_range = 0.
    max_range: 120.0
    # Occlusion rays start this far (m) along the normal.
    occlusion_offset: 0.05
    # Request limits: larger requests are answered with TOO_LARGE.
    max_points: 200000
    max_views: 5000
    max_point_views: 200000000
    max_range_limit: 1000.0
    # Predictor for requests that name none; "" = learned once trained weights ship, else smith.
    default_predictor: ""
    # Learned predictor: weights file ("" = the shipped model), torch device (cpu, cuda, auto),
    # points per chunk, torch threads (0 = default), fp32, bf16 or auto (bf16 on a GPU or a CPU
    # with AMX or AVX512-BF16), and which output to serve.
    weights: ""
    device: auto
    batch_size: 2048
    threads: 0
    precision: auto
    target: completeness
    # Image branch (use_images requests, or predictor learned_images): its weights file ("" =
    # the shipped learned_images.pt) and the pre-flight folder it reads at start-up and again
    # with each new proxy (proxy_builder's stream mode writes one to <work_dir>/preflight)
    # (recorded.json with the flight log's poses, images/00000.png ...); "" = none, and
    # use_images requests are answered MODEL_UNAVAILABLE.
    image_weights: ""
    preflight_dir: ""
