"""Stage II candidates and the non-learned planners."""
