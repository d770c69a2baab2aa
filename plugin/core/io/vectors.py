"""Vector files: polygons read with OGR, tie planes written as a GeoPackage layer."""

import os

import numpy as np

from ..atomic import finish_partial, partial_path, remove_quietly
from ..errors import InputError, OutputError
from ..progress import ensure
from .staging import wrap_os_error

# --- GeoPackage --------------------------------------------------------------------------------
GPKG_LAYER = "tie_planes"
GPKG_FIELDS = (("plane_id", "int"), ("n_points", "int"), ("n_strips", "int"), ("strips", "str"),
               ("s1", "real"), ("s2", "real"), ("s3", "real"), ("s4", "real"), ("sigma0_m", "real"),
               ("slope_deg", "real"), ("aspect_deg", "real"), ("source", "str"))


def footprint_to_crs(plane, frame, transformer):
    """A plane's footprint (L east/north) as strip-CRS x, y: vertices lifted onto the plane
    (mean height for vertical planes), L -> ECEF -> CRS."""
    fp = np.asarray(plane.footprint, dtype=float)
    if fp.shape[0] == 0:
        return fp
    n, d = plane.normal, plane.d
    if abs(n[2]) > 1e-6:
        z = -(d + fp @ n[:2]) / n[2]
    else:
        z = np.zeros(len(fp))
    e, nn, _ = transformer.from_ecef(frame.to_ecef(np.column_stack([fp, z])))
    return np.column_stack([e, nn])


def write_planes_gpkg(path, planes, frame, crs_wkt, strip_names=None):
    """GeoPackage layer ``tie_planes``: one feature per plane, footprint polygon in the strip
    CRS, fields GPKG_FIELDS; written to a temporary name, then renamed."""
    from osgeo import ogr, osr

    from ..geo.crs import CrsTransformer

    path = os.fspath(path)
    tr = CrsTransformer(crs_wkt)
    names = list(strip_names) if strip_names else None
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise OutputError(f"{path}: the folder {folder} does not exist")
    tmp = partial_path(path)
    drv = ogr.GetDriverByName("GPKG")
    if os.path.exists(tmp):
        drv.DeleteDataSource(tmp)
    ds = drv.CreateDataSource(tmp)
    if ds is None:
        raise OutputError(f"{path}: cannot create a GeoPackage in {folder}")
    complete = False
    try:
        srs = osr.SpatialReference()
        srs.ImportFromWkt(tr.wkt)
        lyr = ds.CreateLayer(GPKG_LAYER, srs, ogr.wkbPolygon)
        types = {"int": ogr.OFTInteger, "real": ogr.OFTReal, "str": ogr.OFTString}
        for fname, ftype in GPKG_FIELDS:
            lyr.CreateField(ogr.FieldDefn(fname, types[ftype]))
        lyr.StartTransaction()
        for p in planes:
            f = ogr.Feature(lyr.GetLayerDefn())
            strips = [names[k] if names else str(k) for k in p.strips]
            vals = {"plane_id": int(p.plane_id), "n_points": p.n_points, "n_strips": p.n_strips,
                    "strips": ",".join(strips), "s1": float(p.normal[0]), "s2": float(p.normal[1]),
                    "s3": float(p.normal[2]), "s4": float(p.d), "sigma0_m": float(p.sigma0),
                    "slope_deg": p.slope_deg, "aspect_deg": p.aspect_deg, "source": p.source}
            for k, v in vals.items():
                if isinstance(v, float) and not np.isfinite(v):
                    f.SetFieldNull(k)
                else:
                    f.SetField(k, v)
            ring_xy = footprint_to_crs(p, frame, tr)
            if ring_xy.shape[0] >= 3:
                ring = ogr.Geometry(ogr.wkbLinearRing)
                for x, y in np.vstack([ring_xy, ring_xy[:1]]):
                    ring.AddPoint_2D(float(x), float(y))
                poly = ogr.Geometry(ogr.wkbPolygon)
                poly.AddGeometry(ring)
                f.SetGeometry(poly)
            lyr.CreateFeature(f)
        if lyr.CommitTransaction() != 0:
            raise OutputError(f"{path}: writing the GeoPackage failed; is the disk full?")
        complete = True
    finally:
        ds = None
        if not complete:
            for f in (tmp, tmp + "-journal", tmp + "-wal", tmp + "-shm"):
                remove_quietly(f)
    try:
        finish_partial(tmp, path)
    except OSError as exc:
        remove_quietly(tmp)
        raise wrap_os_error(exc, path) from exc
    return path


NAME_FIELDS = ("name", "label", "id")


# --- polygons ----------------------------------------------------------------------------------
def _rings(geom):
    """Rings ((K, 2) arrays) of a (multi)polygon geometry, exterior and holes alike."""
    from osgeo import ogr

    g = geom.GetLinearGeometry() if geom.HasCurveGeometry() else geom
    flat = ogr.GT_Flatten(g.GetGeometryType())
    if flat == ogr.wkbPolygon:
        polys = [g]
    elif flat == ogr.wkbMultiPolygon:
        polys = [g.GetGeometryRef(i) for i in range(g.GetGeometryCount())]
    else:
        return None
    out = []
    for poly in polys:
        for i in range(poly.GetGeometryCount()):
            pts = np.asarray(poly.GetGeometryRef(i).GetPoints() or [], dtype=float)
            if pts.shape[0] >= 3:
                out.append(pts[:, :2])
    return out


def read_polygons(path, crs_wkt, progress=None):
    """The polygons of every layer of an OGR vector file, in the strip CRS: list of
    {"label", "fid", "layer", "rings", "bbox"}; InputError naming the feature otherwise."""
    from osgeo import ogr, osr

    from ..geo.crs import CrsTransformer

    progress = ensure(progress)
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such regions file")
    ds = ogr.Open(path)
    if ds is None:
        raise InputError(f"{path}: not a vector file OGR can read (GeoPackage, shapefile, GeoJSON...)")
    dst = CrsTransformer(crs_wkt).srs
    out = []
    for li in range(ds.GetLayerCount()):
        lyr = ds.GetLayer(li)
        src = lyr.GetSpatialRef()
        ct = None
        if src is None:
            progress.info(f"{path}: layer {lyr.GetName()} has no CRS; taken as the strips' CRS")
        else:
            src = src.Clone()
            src.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
            if not src.IsSame(dst):
                ct = osr.CoordinateTransformation(src, dst)
        defn = lyr.GetLayerDefn()
        fields = {defn.GetFieldDefn(i).GetName().lower(): defn.GetFieldDefn(i).GetName()
                  for i in range(defn.GetFieldCount())}
        name_field = next((fields[n] for n in NAME_FIELDS if n in fields), None)
        for feat in lyr:
            fid = feat.GetFID()
            label = f"layer {lyr.GetName()} fid {fid}" if ds.GetLayerCount() > 1 else f"fid {fid}"
            if name_field and feat.GetField(name_field) not in (None, ""):
                label += f" ({name_field} {feat.GetField(name_field)!r})"
            geom = feat.GetGeometryRef()
            if geom is None or geom.IsEmpty():
                raise InputError(f"{path}: polygon {label} has an empty geometry")
            geom = geom.Clone()
            if ct is not None and geom.Transform(ct) != 0:
                raise InputError(f"{path}: polygon {label} cannot be transformed into the strips' CRS")
            rings = _rings(geom)
            if rings is None:
                raise InputError(f"{path}: feature {label} is a {geom.GetGeometryName()}, not a polygon: "
                                 "regions must be polygons around a planar surface")
            if not rings:
                raise InputError(f"{path}: polygon {label} has no ring of 3 or more vertices")
            allv = np.vstack(rings)
            out.append({"label": label, "fid": fid, "layer": lyr.GetName(), "rings": rings,
                        "bbox": (*allv.min(0), *allv.max(0))})
    if not out:
        raise InputError(f"{path}: holds no polygons")
    return out
