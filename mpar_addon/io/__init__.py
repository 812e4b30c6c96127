"""Camera sources and projector sinks: capture devices, files and the simulated rig in; folders, the http page and a fullscreen window out."""
