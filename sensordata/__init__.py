"""The data layer: sensor frames, datasets and what is done to them before any model sees them."""
