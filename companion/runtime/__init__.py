"""The async shell: the fixed-rate loop, the flight session, the flight log."""
