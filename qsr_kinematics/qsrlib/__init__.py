"""QSRlib-compatible deterministic calculi (RCC-2/4/5/8, QTC_B / QTC_C simplified, argd), 2-D and 3-D.

Vectorised over all frames and ordered pairs; 2-D results reproduce QSRlib (strands_qsr_lib v0.4.1) exactly.
See docs/qsrlib.md. The public names are imported on first use (qsr_kinematics/lazy.py): `qsrk qsrlib` loads
numpy and these modules only, never pandas or JAX.
"""

from ..lazy import lazy_exports

# module -> the public names it defines
_EXPORTS = {
    ".argd": ("argd_codes", "argd_pairs", "parse_argd", "sorted_thresholds"),
    ".mapping": ("RCC_TO_PROJECT", "project_qdc_argd", "to_project_labels"),
    ".names": ("CALCULI",),
    ".output": ("to_frame", "to_qsrlib_json", "to_qsrlib_strings"),
    ".qtc": ("Chains", "chain_codes", "chains", "distance_rate_symbols", "qtc_pairs", "qtc_symbols", "state_codes",
             "state_strings", "state_table"),
    ".rcc": ("RCC8_LABELS", "RCC_FROM_RCC8", "RCC_LABELS", "boxes", "rcc8_codes", "rcc_labels", "rcc_pairs"),
    ".relations": ("QSRResult", "compute"),
    ".trace": ("Trace", "from_dataframe", "from_json", "from_qsrlib_csv", "from_records", "load_trace",
               "pair_indices", "to_records"),
}

__all__ = [
    "CALCULI", "Chains", "QSRResult", "RCC8_LABELS", "RCC_FROM_RCC8", "RCC_LABELS", "RCC_TO_PROJECT", "Trace", "argd_codes",
    "argd_pairs", "boxes", "chain_codes", "chains", "compute", "distance_rate_symbols", "from_dataframe", "from_json",
    "from_qsrlib_csv", "from_records", "load_trace", "pair_indices", "parse_argd", "project_qdc_argd", "qtc_pairs", "qtc_symbols",
    "rcc8_codes", "rcc_labels", "rcc_pairs", "sorted_thresholds", "state_codes", "state_strings", "state_table", "to_frame",
    "to_project_labels", "to_qsrlib_json", "to_qsrlib_strings", "to_records",
]

__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
