"""Stretch one band of a GeoTIFF to 8 bits for display and networks.

Linear map of [p1, p99] (1st and 99th percentile of the valid pixels) onto [1, 255], clipped.
0 is kept for "no data": by default a pixel ≤ 0 has none (the DigitalGlobe samples' fill);
--zero-is-data counts every pixel as data (8-bit rasters whose 0 is dark ground, such as deep
water); --border-fill takes as fill only the zeros connected to the image's border (a rotated
image's corners), and the zeros inside as dark ground. The georeferencing is copied unchanged.
Run by scripts/setup with Debian's python3 (python3-gdal, numpy).
Usage: stretch8.py [--band N] [--zero-is-data | --border-fill] SRC.tif DST.tif
"""
import argparse

import numpy as np
from osgeo import gdal

gdal.UseExceptions()
ap = argparse.ArgumentParser()
ap.add_argument("--band", type=int, default=1)
ap.add_argument("--zero-is-data", action="store_true")
ap.add_argument("--border-fill", action="store_true")
ap.add_argument("src")
ap.add_argument("dst")
args = ap.parse_args()
src, dst = args.src, args.dst
ds = gdal.Open(src)
band = ds.GetRasterBand(args.band).ReadAsArray().astype(np.float64)
if args.zero_is_data:
    nodata = np.zeros(band.shape, bool)
elif args.border_fill:
    zero = band <= 0
    nodata = np.zeros(band.shape, bool)
    nodata[0, :], nodata[-1, :], nodata[:, 0], nodata[:, -1] = zero[0, :], zero[-1, :], zero[:, 0], zero[:, -1]
    while True:  # grow the border's zeros through 4-connected zeros
        grown = nodata.copy()
        grown[1:, :] |= nodata[:-1, :]
        grown[:-1, :] |= nodata[1:, :]
        grown[:, 1:] |= nodata[:, :-1]
        grown[:, :-1] |= nodata[:, 1:]
        grown &= zero
        if (grown == nodata).all():
            break
        nodata = grown
else:
    nodata = band <= 0
valid = band[~nodata]
p1, p99 = np.percentile(valid, [1.0, 99.0])
out = np.clip(1.0 + (band - p1) * 254.0 / (p99 - p1), 1.0, 255.0)
out[nodata] = 0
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
