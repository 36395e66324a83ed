"""Training of the motion networks: data (:mod:`.data`), loop (:mod:`.trainer`),
synthetic tracked sweeps for tests (:mod:`.synthetic`)."""
