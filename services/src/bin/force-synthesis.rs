#[global_allocator]
static ALLOCATOR: haptics_services::alloc_count::CountingAllocator = haptics_services::alloc_count::CountingAllocator;

fn main() {
    haptics_services::service_main(haptics_services::force::SERVICE, haptics_services::force::run)
}
