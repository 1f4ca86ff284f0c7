"""What a run did: the run's summary and verdict as it streams, and `bilateral inspect`'s
account of a trace file.

* ``summary``       the run's summary and verdict (``RunSummary``, ``for_config``), fed the
  rows as ``simulate`` and ``run`` produce them, and stored in the trace
* ``accumulators``  the constant-memory pieces both summaries are built of: delayed
  tracking errors, contacts, faults, latency histograms, energy
* ``trace_summary`` what a trace's metadata (``Context``) and samples (``TraceSummary``)
  say, recomputed from the file, never copied from the stored summary
* ``report``        the entry of `bilateral inspect`: ``inspect_trace`` reads a trace in one
  streamed pass; ``format_report`` and ``CsvExport`` are importable from it
* ``report_text``   the report as the lines `bilateral inspect` prints
* ``csv_export``    one CSV row per period, bit for bit
* ``plots``         the paper-style figures from a bounded envelope of the rows
"""
