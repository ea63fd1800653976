# Keep every point of the cloud.
name: none
