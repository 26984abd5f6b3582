"""FITS export of the science images of a results file (astropy, optional extra ``fits``).

:func:`export_fits` writes one FITS file per finished job that has images, named
``<sweep>_<index>_<key>.fits`` (``index`` = the job's row in ``/jobs``), and an
``index.csv`` listing every file with the job's parameters and scalar results.  Each file
holds:

- the primary HDU: the long-exposure PSF (float64, in units of the diffraction-limited PSF
  peak: ``IMGNORM``), EXTNAME ``PSF``;
- an image extension ``CORONAGRAPHIC``: the perfect-coronagraph image, same units;
- a table extension ``CONTRAST``: ``SEP_LD`` (lambda/D), ``SEP_MAS`` (mas), ``CONTRAST``
  (annulus standard deviation / PSF peak) and ``CONTRAST_MEAN``, when the job has them.

Both images carry a linear WCS of offsets from the optical axis: the primary one in mas
(``CTYPEi = XOFFSET/YOFFSET``, ``CUNITi = mas``, ``CDELTi`` = pixel scale, ``CRPIXi`` =
the axis pixel, ``CRVALi = 0``) and an alternate one ``A`` in lambda/D; ``PIXSCALE`` (mas
per pixel), ``WAVELEN`` (m), ``LAMBDAD`` (mas), ``PXPERLD``, ``TELDIAM``; the job's
configuration (``MAG``, ``R0``, ``BEAM``, ``SPLIT``, ``GAIN1``, ``GAIN2``, ``STAGES``, ``SEED``,
``DURATION``, ``BURNIN``, ``JOBKEY``, ``JOBINDEX``, ``KIND``), its results (``STATUS``,
``WFE``, ``WFE1``, ``WFE2``, ``STREHL``, ``C40MAS``, ``NPSF``), the provenance (``SWEEP``,
``CAOVER``, ``GITCOMM``, ``GITDIRTY``, ``SCHEMA``, ``SRCFILE``) and, as a long string, the
sweep's base configuration (``CONFIG``, JSON; the job's parameters above override it).
"""

from __future__ import annotations

import csv
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from caosweep.params import CONFIG_PARAMETERS
from caosweep.store.hdf5 import open_read, read_attrs, read_table
from caosweep.store.images import ImageGeometry, config_from_attrs, image_geometry

#: Message of the ImportError raised when astropy is missing.
MISSING_MESSAGE = ("FITS export needs astropy, the optional extra 'fits': "
                   "pip install 'caosweep[fits]'")

#: Columns of index.csv besides the file name.
INDEX_COLUMNS = ("index", "key", "kind", "status", *CONFIG_PARAMETERS, "seed", "wfe_nm",
                 "wfe_nm_stderr", "contrast_40mas", "strehl")


def available() -> bool:
    """True if astropy's FITS module (the ``fits`` extra) can be imported."""
    try:
        import astropy.io.fits  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass(frozen=True)
class FitsExport:
    """What :func:`export_fits` wrote.

    Attributes
    ----------
    files : list of pathlib.Path
        The FITS files, in /jobs order.
    index : pathlib.Path
        The index.csv listing them.
    skipped : int
        Jobs of /jobs without images (not finished, failed, or no image recorded).
    notes : list of str
        Remarks for the user (e.g. inconsistent geometry).
    """

    files: list
    index: Path
    skipped: int
    notes: list = field(default_factory=list)


def _num(value):
    """A FITS-safe header value: FITS has no NaN, so NaN and None become None (a card
    with an undefined value)."""
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    v = float(value)
    if not math.isfinite(v):
        return None
    return v


def wcs_cards(geom: ImageGeometry, shape: tuple[int, int]) -> list[tuple[str, object, str]]:
    """The WCS header cards of an image of ``shape`` (ny, nx) with the optical axis at its
    centre pixel.

    Parameters
    ----------
    geom : ImageGeometry
        Image sampling (:func:`caosweep.store.images.image_geometry`).
    shape : tuple of int
        (ny, nx) of the image array (FITS axis 1 is x, the last numpy axis).

    Returns
    -------
    list of (keyword, value, comment)
    """
    ny, nx = shape
    cards: list[tuple[str, object, str]] = [("WCSAXES", 2, "two image axes"),
                                           ("WCSNAME", "offset", "offsets from the optical "
                                                                 "axis [mas]")]
    for i, (n, name) in enumerate(((nx, "XOFFSET"), (ny, "YOFFSET")), start=1):
        cards += [(f"CTYPE{i}", name, "linear offset from the optical axis"),
                  (f"CUNIT{i}", "mas", "milliarcseconds"),
                  (f"CRPIX{i}", (n + 1) / 2.0, "optical axis pixel (1-based)"),
                  (f"CRVAL{i}", 0.0, "offset at CRPIX [mas]"),
                  (f"CDELT{i}", geom.pixel_scale_mas, "pixel scale [mas]")]
    cards.append(("WCSNAMEA", "lambda/D", "offsets from the optical axis [lambda/D]"))
    for i, (n, name) in enumerate(((nx, "XOFFSET"), (ny, "YOFFSET")), start=1):
        cards += [(f"CTYPE{i}A", name, "linear offset from the optical axis"),
                  (f"CUNIT{i}A", "", "lambda/D (dimensionless)"),
                  (f"CRPIX{i}A", (n + 1) / 2.0, "optical axis pixel (1-based)"),
                  (f"CRVAL{i}A", 0.0, "offset at CRPIX [lambda/D]"),
                  (f"CDELT{i}A", 1.0 / geom.px_per_lambda_d, "pixel size [lambda/D]")]
    cards += [("PIXSCALE", geom.pixel_scale_mas, "[mas/pixel] image pixel scale"),
              ("WAVELEN", geom.wavelength_m, "[m] science wavelength"),
              ("LAMBDAD", geom.lambda_over_d_mas, "[mas] lambda/D"),
              ("PXPERLD", geom.px_per_lambda_d, "image pixels per lambda/D"),
              ("TELDIAM", geom.diameter_m, "[m] telescope diameter")]
    return cards


def job_cards(row: dict, attrs: dict) -> list[tuple[str, object, str]]:
    """Configuration, result and provenance cards of one job.

    Parameters
    ----------
    row : dict
        The job's row of :func:`caosweep.store.hdf5.read_table`.
    attrs : dict
        The file's root attributes.

    Returns
    -------
    list of (keyword, value, comment)
    """
    times = run_times(attrs)
    return [
        ("SWEEP", str(attrs.get("sweep_name", "")), "sweep name"),
        ("JOBKEY", str(row["key"]), "job key (hash of its configuration)"),
        ("JOBINDEX", int(row["index"]) if "index" in row else -1, "row in /jobs"),
        ("KIND", str(row.get("kind", "grid")), "grid, search1 or search2"),
        ("MAG", _num(row["mag"]), "guide-star I magnitude"),
        ("R0", _num(row["r0"]), "[m] Fried parameter at 550 nm"),
        ("BEAM", str(row["beam"]), "beam split: grey or dichroic"),
        ("SPLIT", _num(row["split"]), "grey fraction of the light to stage 1"),
        ("GAIN1", _num(row["gain1"]), "stage-1 integrator gain"),
        ("GAIN2", _num(row["gain2"]), "stage-2 integrator gain"),
        ("STAGES", int(row["stages"]), "1 = stage 1 alone, 2 = CAO"),
        ("SEED", _num(row.get("seed")), "job seed"),
        ("DURATION", _num(times["duration_s"]), "[s] simulated time"),
        ("BURNIN", _num(times["burn_in_s"]), "[s] burn-in excluded"),
        ("STATUS", str(row["status"]), "job status"),
        ("WFE", _num(row.get("wfe_nm")), "[nm] residual WFE after the last stage"),
        ("WFE1", _num(row.get("wfe_stage1_nm")), "[nm] residual WFE after stage 1"),
        ("WFE2", _num(row.get("wfe_stage2_nm")), "[nm] residual WFE after stage 2"),
        ("STREHL", _num(row.get("strehl")), "long-exposure Strehl ratio"),
        ("C40MAS", _num(row.get("contrast_40mas")), "raw contrast at 40 mas"),
        ("NPSF", _num(row.get("n_psf")), "short exposures averaged"),
        ("CAOVER", str(attrs.get("package_version", "")), "cao-sweep version"),
        ("GITCOMM", str(attrs.get("git_commit", ""))[:40], "git commit of the code"),
        ("GITDIRTY", bool(attrs.get("git_dirty", False)), "uncommitted changes in the code"),
        ("SCHEMA", _num(attrs.get("schema_version")), "results-file schema version"),
    ]


def run_times(attrs: dict) -> dict:
    """Simulated time and burn-in of the jobs of a results file.

    Parameters
    ----------
    attrs : dict
        The file's root attributes.

    Returns
    -------
    dict
        ``duration_s`` and ``burn_in_s``: from ``config_json`` for a single-job file, else
        from the spec's ``[sweep]`` table (``spec_text``) with the spec's defaults (1 s,
        burn-in ``min(0.1, duration / 2)``), which the jobs use instead of the base
        configuration's run section.
    """
    if attrs.get("config_json"):
        run = config_from_attrs(attrs).get("run", {})
        return {"duration_s": run.get("duration_s"), "burn_in_s": run.get("burn_in_s")}
    try:
        sweep = tomllib.loads(str(attrs.get("spec_text", ""))).get("sweep", {})
    except tomllib.TOMLDecodeError:
        sweep = {}
    duration = float(sweep.get("duration_s", 1.0))
    return {"duration_s": duration,
            "burn_in_s": float(sweep.get("burn_in_s", min(0.1, 0.5 * duration)))}


def _header(fits, cards):
    h = fits.Header()
    for key, value, comment in cards:
        h[key] = (value, comment)
    return h


def export_fits(path, directory, overwrite: bool = True) -> FitsExport:
    """Write every finished job's PSF and coronagraphic image as a FITS file.

    Parameters
    ----------
    path : path-like
        A cao-sweep results file.
    directory : path-like
        Output directory (created if needed).
    overwrite : bool, optional
        Replace existing files of the same name (default True).

    Returns
    -------
    FitsExport

    Raises
    ------
    ImportError
        If astropy is not installed (the message names the extra to install).
    """
    try:
        from astropy.io import fits
    except ImportError:
        raise ImportError(MISSING_MESSAGE) from None
    path, directory = Path(path), Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    attrs = read_attrs(path)
    geom = image_geometry(config_from_attrs(attrs))
    table = read_table(path)
    notes: list[str] = []
    config_text = str(attrs.get("base_config_json") or attrs.get("config_json") or "")
    name = str(attrs.get("sweep_name") or path.stem)
    files, index_rows = [], []
    with open_read(path) as f:
        r = f["results"]
        keys = [k.decode() if isinstance(k, bytes) else str(k) for k in r["key"][()]]
        last = {k: i for i, k in enumerate(keys)}
        sep_l = r["separation_lambda_d"][()] if "separation_lambda_d" in r else None
        sep_m = r["separation_mas"][()] if "separation_mas" in r else None
        if sep_l is not None and sep_m is not None and len(sep_l) and sep_l[0] > 0:
            ratio = float(sep_m[0] / sep_l[0])
            if not math.isclose(ratio, geom.lambda_over_d_mas, rel_tol=1e-6):
                notes.append(f"lambda/D of the configuration ({geom.lambda_over_d_mas:.6g} "
                             f"mas) differs from the file's separations ({ratio:.6g} mas)")
        for _, row in table.iterrows():
            i = last.get(str(row["key"]))
            if i is None or "psf" not in r or "coronagraphic_psf" not in r:
                continue
            psf, coro = r["psf"][i], r["coronagraphic_psf"][i]
            if not (np.all(np.isfinite(psf)) and np.all(np.isfinite(coro))):
                continue
            cards = wcs_cards(geom, psf.shape) + job_cards(row.to_dict(), attrs)
            cards += [("IMGNORM", "PSF peak", "image unit: diffraction-limited PSF peak"),
                      ("SRCFILE", path.name, "cao-sweep results file")]
            primary = fits.PrimaryHDU(psf, _header(fits, cards + [("EXTNAME", "PSF",
                                                                   "long-exposure PSF")]))
            if config_text:
                primary.header["CONFIG"] = (config_text, "sweep base configuration (JSON)")
            hdus = [primary, fits.ImageHDU(coro, _header(fits, cards + [
                ("EXTNAME", "CORONAGRAPHIC", "perfect-coronagraph image")]))]
            if sep_l is not None and "contrast" in r and r["contrast"].shape[1] == len(sep_l):
                cols = [fits.Column("SEP_LD", "D", unit="lambda/D", array=sep_l)]
                if sep_m is not None:
                    cols.append(fits.Column("SEP_MAS", "D", unit="mas", array=sep_m))
                cols.append(fits.Column("CONTRAST", "D", array=r["contrast"][i]))
                if "contrast_stderr" in r:
                    cols.append(fits.Column("CONTRAST_STDERR", "D",
                                            array=r["contrast_stderr"][i]))
                if "contrast_mean" in r:
                    cols.append(fits.Column("CONTRAST_MEAN", "D", array=r["contrast_mean"][i]))
                hdus.append(fits.BinTableHDU.from_columns(cols, name="CONTRAST"))
            index = int(row["index"]) if "index" in row else len(files)
            out = directory / f"{name}_{index:04d}_{row['key']}.fits"
            fits.HDUList(hdus).writeto(out, overwrite=overwrite)
            files.append(out)
            index_rows.append([out.name] + [row.get(c, "") for c in INDEX_COLUMNS])
    index_path = directory / "index.csv"
    with open(index_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("file",) + INDEX_COLUMNS)
        for vals in index_rows:
            w.writerow([repr(float(v)) if isinstance(v, (float, np.floating)) else v
                        for v in vals])
    return FitsExport(files=files, index=index_path, skipped=len(table) - len(files),
                      notes=notes)


def read_config(header) -> dict:
    """The base configuration recorded in a FITS header by :func:`export_fits`.

    Parameters
    ----------
    header : astropy.io.fits.Header
        The primary header of an exported file.

    Returns
    -------
    dict
        The parsed ``CONFIG`` JSON (empty when absent).
    """
    text = header.get("CONFIG", "")
    return json.loads(text) if text else {}
