"""Stretch an 11-bit panchromatic GeoTIFF to 8 bits for display and networks.

Linear map of [p1, p99] (1st and 99th percentile of the non-zero pixels) onto [1, 255], clipped.
0 is kept for "no data". The georeferencing is copied unchanged. Run by scripts/setup with
Debian's python3 (python3-gdal, numpy). Usage: stretch8.py SRC.tif DST.tif
"""
import sys

import numpy as np
from osgeo import gdal

gdal.UseExceptions()
src, dst = sys.argv[1], sys.argv[2]
ds = gdal.Open(src)
band = ds.GetRasterBand(1).ReadAsArray().astype(np.float64)
valid = band[band > 0]
p1, p99 = np.percentile(valid, [1.0, 99.0])
out = np.clip(1.0 + (band - p1) * 254.0 / (p99 - p1), 1.0, 255.0)
out[band <= 0] = 0
drv = gdal.GetDriverByName("GTiff")
o = drv.Create(dst, ds.RasterXSize, ds.RasterYSize, 1, gdal.GDT_Byte, ["COMPRESS=DEFLATE"])
o.SetGeoTransform(ds.GetGeoTransform())
o.SetProjection(ds.GetProjection())
ob = o.GetRasterBand(1)
ob.WriteArray(np.round(out).astype(np.uint8))
ob.SetNoDataValue(0)
o.FlushCache()
o = None
print(f"{src}: p1={p1:.1f} p99={p99:.1f} -> 1..255")
