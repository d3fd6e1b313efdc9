/proxy_builder:
  ros__parameters:
    # Where the proxy comes from: "file" (mesh, CityJSON or GeoJSON footprints).
    source: file
    # The scene file; relative paths are relative to the working directory.
    source_path: ""
    # Keep a square block of this side (m) around the model centre; 0 = whole model.
    crop_size: 0.0
    # Or an explicit box xmin, ymin, xmax, ymax in the file's coordinates; all zero = none.
    crop: [0.0, 0.0, 0.0, 0.0]
    # Proxy level: box, coarse, inter, fine; empty = guess from the file.
    level: ""
    # Spacing (m) of the sample points published on /proxy/samples.
    sample_spacing: 2.0
    sample_seed: 0
    frame_id: map
    # Most sample points drawn in the RViz marker.
    max_marker_points: 20000
