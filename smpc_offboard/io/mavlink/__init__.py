"""The vehicle link: its configuration (config.py, pure) and the MAVLink side (mavlink.py,
pymavlink over UDP or any pymavlink connection; pymav.py, the pymavlink glue the mock
shares). Importing this package imports neither: the core reads `link.config` alone."""
