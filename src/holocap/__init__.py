"""holocap: holistic markerless performance capture."""
