"""The scan pipeline: the simulated laser scanner, cloud processing, point files, and the scan / upload commands."""
