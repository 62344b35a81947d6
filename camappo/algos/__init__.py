"""Learners: ppo (MAPPO / Ad-MAPPO / CA-MAPPO), curriculum (Algorithm 1)."""
