"""What every process shell shares: systemd notification (``sd_notify``), signal
handling (``signals``), the site file and environment overrides (``site_args``)
and the exit-code contract (``exit_codes``). Imports nothing of ours outside
``schemas``."""
