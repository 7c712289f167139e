fn main() {
    haptics_services::service_main(haptics_services::camera::SERVICE, haptics_services::camera::run)
}
