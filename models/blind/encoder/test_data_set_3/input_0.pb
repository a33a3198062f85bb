BspeedJ0δωνA―‘ξAι*οAά{οAψRοA\wοAƒqοAΤFπAM
ρAiρAωMςAvuςA