"""Reports: tables, plots and replays built from run directories."""
