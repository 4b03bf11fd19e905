"""One module per stage of the SCAFusion data flow; assembled in ``scafusion_core.model``."""
