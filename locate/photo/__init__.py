"""The query side of localization: a photo, a label map or mask PNGs read into a query
(:mod:`locate.photo.query`, :mod:`locate.photo.png`)."""
