"""AgriNav: LiDAR row following through GNSS outages, rice-vs-weed detection, rice-safe spraying."""

__version__ = "0.1.0"
