"""The descriptor pool of the service's protobuf messages."""

from google.protobuf import descriptor_pool

POOL = descriptor_pool.DescriptorPool()
