"""What an experiment is: typed configs, records, trajectories and pose sets. Pure; imports nothing of ours."""
