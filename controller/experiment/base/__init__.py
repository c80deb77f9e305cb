"""What the crane's and the arm's demos share: the configuration, the processes and the scheduler probes, the
recording, the legs and their metrics, the late cycles by cause, the acceptance, the timing plot and the report's
text and page. Nothing here imports a demo or a report above it (.importlinter, experiment-layers)."""
