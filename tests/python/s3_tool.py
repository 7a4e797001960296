"""The object-storage tests' S3 side: moto's S3 server on loopback, and boto3 (AWS's own client) as the
independent reader and writer of what is in its buckets.

    s3_tool.py serve PORT            moto's server on 127.0.0.1:PORT; prints "ready", stops at stdin EOF
    s3_tool.py mb s3://BUCKET
    s3_tool.py put-dir DIR s3://B/P  every file under DIR, by relative path
    s3_tool.py get-prefix s3://B/P DIR
    s3_tool.py ls s3://B/P           one key (relative to P) per line
    s3_tool.py uploads s3://B/P      multipart uploads begun and neither completed nor aborted, one per line
    s3_tool.py get s3://B/KEY FILE | put FILE s3://B/KEY | rm s3://B/KEY

The endpoint and credentials come from AWS_ENDPOINT_URL and AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY.
"""

import os
import sys


def split(url):
    assert url.startswith("s3://"), url
    bucket, _, prefix = url[len("s3://"):].partition("/")
    return bucket, prefix.strip("/")


def client():
    import boto3

    return boto3.client(
        "s3",
        endpoint_url=os.environ["AWS_ENDPOINT_URL"],
        region_name=os.environ.get("AWS_REGION", "us-east-1"),
    )


def keys(s3, bucket, prefix):
    start = prefix + "/" if prefix else ""
    found = []
    for page in s3.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=start):
        found.extend(item["Key"] for item in page.get("Contents", []))
    return sorted(found), start


def main(argv):
    command = argv[0]
    if command == "serve":
        import logging

        from moto.server import ThreadedMotoServer

        # One log line per request would bury a failing test's own output.
        logging.getLogger("werkzeug").setLevel(logging.ERROR)

        server = ThreadedMotoServer(ip_address="127.0.0.1", port=int(argv[1]), verbose=False)
        server.start()
        print("ready", flush=True)
        sys.stdin.read()
        server.stop()
        return 0
    s3 = client()
    if command == "mb":
        bucket, _ = split(argv[1])
        s3.create_bucket(Bucket=bucket)
    elif command == "put-dir":
        root = argv[1]
        bucket, prefix = split(argv[2])
        for folder, _, files in os.walk(root):
            for name in sorted(files):
                path = os.path.join(folder, name)
                rel = os.path.relpath(path, root).replace(os.sep, "/")
                s3.upload_file(path, bucket, f"{prefix}/{rel}" if prefix else rel)
    elif command == "get-prefix":
        bucket, prefix = split(argv[1])
        found, start = keys(s3, bucket, prefix)
        for key in found:
            path = os.path.join(argv[2], key[len(start):])
            os.makedirs(os.path.dirname(path), exist_ok=True)
            s3.download_file(bucket, key, path)
    elif command == "ls":
        bucket, prefix = split(argv[1])
        found, start = keys(s3, bucket, prefix)
        for key in found:
            print(key[len(start):])
    elif command == "uploads":
        bucket, prefix = split(argv[1])
        listed = s3.list_multipart_uploads(Bucket=bucket, Prefix=prefix)
        for upload in listed.get("Uploads", []):
            print(upload["Key"])
    elif command == "get":
        bucket, key = split(argv[1])
        s3.download_file(bucket, key, argv[2])
    elif command == "put":
        bucket, key = split(argv[2])
        s3.upload_file(argv[1], bucket, key)
    elif command == "rm":
        bucket, key = split(argv[1])
        s3.delete_object(Bucket=bucket, Key=key)
    else:
        print(f"unknown command {command}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
