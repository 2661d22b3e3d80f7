"""Offline safety datasets: episodes, Minari storage and flat transition arrays."""
