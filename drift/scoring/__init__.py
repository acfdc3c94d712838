"""PDM scorer (NAVSIM v1 PDMS, v2 EPDMS): numpy / scipy / shapely only, no torch."""
