"""The workspace and the job protocol, bpy-free foundations above core/ and io/.

``workspace.py``: a workspace folder (its manifest, fingerprints, the one-writer lock);
``job.py``: background jobs as a file protocol in a work folder (launch, status, cancel, wait).
The job process's entry, which runs a job kind, is ``pipeline/runner/job_worker.py``.
"""
