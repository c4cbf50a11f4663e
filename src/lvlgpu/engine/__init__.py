"""Running the work: a scan set to a cloud (``cloud.scan_to_cloud``, fed by the ``frames``
reader, computing with the rangefinder's kernels), one whole scan set (``job.run_scanset``), many
(``batch``)."""
