"""What a run leaves: its metrics (Table 1, chatter, saturation), its run directory and plots."""
