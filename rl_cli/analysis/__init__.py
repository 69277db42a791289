"""Reading runs back and aggregating them: run directories, bootstrap intervals, IQM (rliable's aggregate)."""
