-- The W3C traceparent of the request that submitted a job: its attempts' spans link to it.
ALTER TABLE jobs ADD COLUMN traceparent TEXT;
