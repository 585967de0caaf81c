# Prometheus scrape configuration for srtf's /metrics (text format 0.0.4).
# Series: srtf_jobs_queued, srtf_jobs_running, srtf_jobs_total,
# srtf_job_duration_seconds, srtf_frames_total, srtf_frame_duration_seconds,
# srtf_frames_abandoned_total, srtf_gpu_resident_bytes, srtf_gpu_budget_bytes,
# srtf_gpu_uploads_total, srtf_gpu_evictions_total, srtf_stream_dropped_total,
# srtf_http_requests_total, srtf_renderer_info.
scrape_configs:
  - job_name: srtf
    scrape_interval: 15s
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:8080"]
