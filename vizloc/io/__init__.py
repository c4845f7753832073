"""Inputs and outputs: frame sources (videos, image folders), video writing, tracks (CSV, GPX,
WGS84 → ENU, arc length) and the datasets folder."""
