# Base images are pinned; apt packages follow the pinned base release, and pip installs the
# project itself (its versions live in pyproject.toml).
ignored:
  - DL3008
  - DL3013
failure-threshold: warning
