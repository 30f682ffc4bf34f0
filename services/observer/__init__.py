"""The obstacle observer service: position measurements in, GPIO estimates with their error bound out."""
