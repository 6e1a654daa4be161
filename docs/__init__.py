"""The docs site; a package only so that pytest imports docs/conftest.py as `docs.conftest`, not `conftest`."""
