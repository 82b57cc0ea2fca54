"""The example configurations and DBC files, shipped with the package as ``quatd.examples``
(the bench and the demo build on them; ``importlib.resources.files("quatd.examples")``)."""
