"""The radio truth: ray-traced radio fields, the dataset of them, and the spectrum scanner."""
