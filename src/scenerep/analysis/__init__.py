"""Reading results back: training curves, tables over seeds, raster frames of a scene."""
