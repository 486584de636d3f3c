"""What every process shell shares: systemd notification (``sd_notify``), signal
handling (``signals``), the site file and environment overrides (``site_args``),
the exit-code contract (``exit_codes``) and the end of start-up
(``startup``: freeze what the warm-up left alive). Imports nothing of ours outside
``schemas``."""
